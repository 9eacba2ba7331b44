# Fit the roughness of two pbr spheres of examples/pbr_showcase.yaml (a gold metal, true
# 0.5, and a blue dielectric, true 0.75) from a rendered target, at 256x256 and 64 spp a
# step, on the GPU; gradients by path replay (memory of one batch whatever the spp):
#   torchpt fit-materials --config configs/train/materials-pbr-gpu.yaml
# configs/train/materials-pbr-cpu.yaml is the same job reduced for a CPU.
device: cuda
out: out/fit-materials-pbr
scene: examples/pbr_showcase.yaml
resolution: 256x256
max_depth: null
integrator: nee
gradients: replay
target:
  image: null
  spp: 1024
  seed: 1000003
  materials: null            # the scene's own values are the truth
fit:
  materials:
    m2: {roughness: 0.15}
    d3: {roughness: 0.4}
  textures: null
  steps: 60
  spp: 64
  lr: 0.05
  final_lr: 0.1
  loss: relmse
  log_every: 10
  preview_spp: 256
  seed: 0
