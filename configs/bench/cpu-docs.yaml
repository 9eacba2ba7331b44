# The CPU ladder behind the plots in docs/ACCURACY.md (a few minutes on 2 cores).
#   torchpt bench --config configs/bench/cpu-docs.yaml
name: cpu-docs
device: cpu
scenes: [cornell, cornell-spheres]
resolution: [32, 32]
spp: [1, 2, 4, 8, 16, 32]
repeats: 1
warmup: true
baseline: naive
reference: {spp: 512, integrator: nee, cache: bench_out/reference_cache}
out: bench_out/cpu-docs
variants:
  naive: {integrator: naive}
  nee: {integrator: nee}
  nee+denoise: {integrator: nee, denoise: {}}
