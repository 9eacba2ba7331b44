# CPU smoke run: well under a minute on 2 CPU cores (first run renders and caches the
# references; later runs reuse them).
#   torchpt bench --config configs/bench/cpu-smoke.yaml
name: cpu-smoke
device: cpu
scenes: [cornell, cornell-spheres]
resolution: [16, 16]
max_depth: 5
spp: [1, 2, 4]
repeats: 1
warmup: false
baseline: naive
reference: {spp: 64, integrator: nee, cache: bench_out/reference_cache}
out: bench_out/cpu-smoke
variants:
  naive: {integrator: naive}
  nee: {integrator: nee}
  nee+denoise: {integrator: nee, denoise: {levels: 3}}   # skipped if torchpt.denoise.atrous is missing
