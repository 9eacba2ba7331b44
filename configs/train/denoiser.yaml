# Learn the A-Trous denoiser's phi's from torchpt's own renders, at a size for a CPU
# (85 s on an idle 2-core machine from a cold cache, references included; denoiser-gpu.yaml
# is the same job at 128x128):
#   torchpt train-denoiser --config configs/train/denoiser.yaml
# Every key maps onto torchpt.training.denoiser.TrainDenoiserConfig; unknown keys are
# errors. The learned settings land in <out>/denoise.yaml (a render config holding only
# the denoise: block), with metrics.json, comparison.png and checkpoint.pt.
device: auto                 # cpu | cuda | cuda:N | auto
out: out/train-denoiser
data:
  scenes: [cornell-spheres]  # trained on (built-in names or scene files)
  validation: [cornell]      # only scored: a scene the phi's never saw
  resolution: 64x64          # every scene; null keeps each scene's own
  input_spp: 4               # the noisy renders the filter will see ...
  inputs_per_scene: 4        # ... this many per scene, seeds seed ... seed+n-1
  reference_spp: 1024        # the target, rendered with nee once and cached
  integrator: nee            # of the noisy renders: nee | naive
  max_depth: null            # null: each scene's DEPTH
  seed: 1
  cache: null                # reference cache folder; null: <out>/cache
train:
  steps: 200
  lr: 0.05                   # Adam, on the log-phi's
  loss: relmse               # relmse | smape | l1, on linear HDR
  crop: 32                   # square crops per step; null: whole images
  batch: 8                   # crops per step
  per_level: true            # one phi set per level
  checkpoint_every: 50
  log_every: 10
  seed: 0                    # of the crop choice
denoise:                     # where the fit starts, and which inputs the filter takes
  levels: 5
  demodulate_albedo: true
  use_variance: false
