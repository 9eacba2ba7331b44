# The efficiency table of gpu-vs-mitsuba.yaml in CI size on the CPU (Mitsuba scalar_rgb):
# two built-in scenes at 16², seconds on 2 cores. Skipped when mitsuba is not installed.
#   torchpt bench --config configs/bench/cpu-vs-mitsuba-smoke.yaml
# The CPU table of docs/PERFORMANCE.md is this config with --scene-dir ../shared/scenes
# and the scenes, resolution and spp given there.
name: cpu-vs-mitsuba-smoke
device: cpu
ladder: false
out: bench_out/cpu-vs-mitsuba-smoke
versus:
  scenes: [cornell, cornell-spheres]
  resolution: 16
  spp: 16
  ref_spp: 512
  ref_pass_spp: 512
  rounds: 2
