# Full GPU benchmark: 512x512 Cornell scenes, the spp ladder to 512, every variant, an
# 8192-spp nee reference per scene (cached in bench_out/reference_cache and reused),
# then the stress part at 256x256 / 256 spp. The `mitsuba:` section needs
# `pip install torchpt[compare]`; it is skipped with a message where mitsuba is missing.
#   torchpt bench --config configs/bench/gpu-full.yaml
#   torchpt bench --config configs/bench/gpu-full.yaml --scenes cornell --skip-stress
name: gpu-full
device: cuda
scenes: [cornell, cornell-spheres]
resolution: [512, 512]
spp: [1, 2, 4, 8, 16, 32, 64, 128, 256, 512]
repeats: 2
warmup: true
baseline: naive
reference: {spp: 8192, integrator: nee, cache: bench_out/reference_cache}
out: bench_out/gpu-full
variants:
  naive: {integrator: naive}
  naive+denoise: {integrator: naive, denoise: {}}
  nee: {integrator: nee}
  nee+denoise: {integrator: nee, denoise: {}}
  nee+denoise-var: {integrator: nee, denoise: {use_variance: true, use_albedo: true}}
  nee-nosort: {integrator: nee, sort_materials: false}
  nee-nocompact: {integrator: nee, compact: false}
  nee-rr: {integrator: nee, russian_roulette: true}
  nee-brute: {integrator: nee, accel: brute, max_spp: 64}
stress:
  scene: cornell-spheres
  resolution: 256
  spp: 256
mitsuba:
  scenes: [cornell, cornell-spheres]
  resolution: [256, 256]
  spp: 1024
  chunks: 16
  ref_spp: 16384
