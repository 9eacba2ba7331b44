# Recover material parameters from an image by gradient descent through the tracer, at
# a size for a CPU (42 s on an idle 2-core machine from a cold cache, target included;
# materials-gpu.yaml is the same job at 128x128 against a 1024-spp target):
#   torchpt fit-materials --config configs/train/materials.yaml
# Every key maps onto torchpt.training.materials.FitMaterialsConfig; unknown keys are
# errors. Writes <out>/materials.yaml (the fitted values), metrics.json, comparison.png.
device: auto                 # cpu | cuda | cuda:N | auto
out: out/fit-materials
scene: cornell               # a built-in name or a scene file
resolution: 64x64            # null: the scene's (or the target image's)
max_depth: null              # null: the scene's DEPTH
integrator: nee
gradients: replay            # replay: memory of one batch at any spp | autograd: records every bounce
target:
  image: null                # an EXR of the scene to match; null: render it as below
  spp: 256                   # the rendered target (cached in <out>/cache)
  seed: 1000003
  materials:                 # what the rendered target changes (the values to recover)
    red: {base_color: [0.25, 0.4, 0.8]}
fit:
  materials:                 # what is fitted, and where it starts (null: the scene's value)
    red: {base_color: [0.5, 0.5, 0.5]}
  textures: null             # texture id -> starting texel value, e.g. {0: 0.5}; fitted texel by texel
  steps: 60
  spp: 4                     # per step: two independent renders of spp/2 (an unbiased loss)
  lr: 0.05                   # Adam ...
  final_lr: 0.1              # ... decaying to lr x final_lr at the last step
  loss: relmse               # relmse | l2 | l1
  log_every: 10
  preview_spp: 64            # of comparison.png
  seed: 0
