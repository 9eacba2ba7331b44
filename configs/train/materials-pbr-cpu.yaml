# Fit the roughness of two pbr spheres of examples/pbr_showcase.yaml (a gold metal, true
# 0.5, and a blue dielectric, true 0.75) from a rendered target, at 64x64 and 8 spp a
# step, on a CPU; gradients by path replay (memory of one batch whatever the spp):
#   torchpt fit-materials --config configs/train/materials-pbr-cpu.yaml
# The GPU job at full size: configs/train/materials-pbr-gpu.yaml.
device: cpu
out: out/fit-materials-pbr-cpu
scene: examples/pbr_showcase.yaml
resolution: 64x64
max_depth: null
integrator: nee
gradients: replay
target:
  image: null
  spp: 256
  seed: 1000003
  materials: null            # the scene's own values are the truth
fit:
  materials:
    m2: {roughness: 0.15}
    d3: {roughness: 0.4}
  textures: null
  steps: 40
  spp: 8
  lr: 0.05
  final_lr: 0.1
  loss: relmse
  log_every: 10
  preview_spp: 64
  seed: 0
