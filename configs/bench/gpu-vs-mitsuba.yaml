# torchpt against Mitsuba 3 (cuda_ad_rgb) at equal error on one GPU: the four scenes of
# ../shared/scenes at 512², Msamples/s, relMSE per sample against a Mitsuba reference,
# the efficiency ratio, first and second render times, peak memory per path.
# A few minutes on an H100, most of it the references and the compiles.
#   torchpt bench --config configs/bench/gpu-vs-mitsuba.yaml [--scene-dir DIR]
name: gpu-vs-mitsuba
device: cuda
ladder: false
out: bench_out/gpu-vs-mitsuba
versus:
  scene_dir: ../shared/scenes
  scenes: [cornell.txt, cornell_spheres.txt, cornell_bunny.txt, cornell_dragon.txt]
  resolution: 512
  spp: 64
  ref_spp: 4096
  ref_pass_spp: 256
  variants:
    eager: {}
    compile: {compile: true}
    # Batches of 8 spp (2M paths): seven after the first, so the batch is a CUDA graph
    # from the third on; the same without graphs for the ratio.
    compile-b8: {compile: true, batch_spp: 8}
    compile-b8-nographs: {compile: true, batch_spp: 8, tracer: {cuda_graphs: false}}
