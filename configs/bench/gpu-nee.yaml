# Next-event estimation against the naive tracer on one GPU, the three scenes of the
# target, in about four minutes on an H100 (the 16384-spp references dominate).
# The reference's own noise adds ~1.5 % to the relMSE of nee at 256 spp (a 4096-spp
# reference added ~6 %, and so understated the better estimator's gain). The ladder
# goes to 512 spp, where a render's fixed cost (~45 ms of launch-bound setup and first
# bounces on an H100) weighs less than at 256.
#   torchpt bench --config configs/bench/gpu-nee.yaml
name: gpu-nee
device: cuda
scenes: [cornell, cornell-spheres, ../shared/scenes/cornell_bunny.txt]
resolution: [256, 256]
max_depth: 8
spp: [1, 2, 4, 8, 16, 32, 64, 128, 256, 512]
# Five timed runs a point, the variants taking turns (median reported): one H100 host
# swung a 512-spp time by ~10 % between runs a minute apart.
repeats: 5
warmup: true
baseline: naive
reference: {spp: 16384, integrator: nee, cache: bench_out/reference_cache}
out: bench_out/gpu-nee
variants:
  naive: {integrator: naive}
  nee: {integrator: nee}
  nee+denoise: {integrator: nee, denoise: {}}
  naive-independent: {integrator: naive, sampler: independent}
  nee-independent: {integrator: nee, sampler: independent}
  naive-compile: {integrator: naive, compile: true}
  nee-compile: {integrator: nee, compile: true}
