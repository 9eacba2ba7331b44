# Next-event estimation against the naive tracer on the CPU, at a resolution where
# per-call overheads no longer dominate (about 5 minutes on 2 idle cores, the 2048-spp
# references included; they are cached).
#   torchpt bench --config configs/bench/cpu-nee.yaml
name: cpu-nee
device: cpu
scenes: [cornell, cornell-spheres, ../shared/scenes/cornell_bunny.txt]
resolution: [128, 128]
max_depth: 8
spp: [1, 2, 4, 8, 16, 32]
repeats: 1
warmup: true
baseline: naive
reference: {spp: 2048, integrator: nee, cache: bench_out/reference_cache}
out: bench_out/cpu-nee
variants:
  naive: {integrator: naive}
  nee: {integrator: nee}
  nee+denoise: {integrator: nee, denoise: {}}
  naive-independent: {integrator: naive, sampler: independent}
  nee-independent: {integrator: nee, sampler: independent}
  naive-compile: {integrator: naive, compile: true}
  nee-compile: {integrator: nee, compile: true}
