# Train the learned A-Trous (a small network predicting the filter's per-pixel phi's and
# level blend) on procedural scenes rendered by torchpt, sized for a 2-core CPU:
#   torchpt train-denoiser --config configs/train/denoiser-net.yaml
# The weights land in <out>/learned_atrous.safetensors (copy it to torchpt/denoise/weights/
# to ship it), with metrics.json, comparison.png and checkpoint.pt. Every key maps onto
# torchpt.training.denoiser.TrainDenoiserConfig.
device: cpu
out: out/train-learned
model: learned               # train the parameter network, not one set of phi's
network: {width: 24, downsample: 2}
threads: 1                   # torch CPU threads: small crops run 9x faster on 1 than on 2 shared cores
data:
  scenes: []                 # no named scenes: only procedural ones
  validation: []
  procedural_train: 32       # random scenes, seeds 0..31 (torchpt.training.procedural)
  procedural_validation: 4   # held out, seeds 1000..1003, never trained on (they pick the weights)
  procedural_seed: 0
  resolution: 64x64
  input_spps: [1, 4, 16]     # one noisy render per spp
  inputs_per_scene: 1
  reference_spp: 64          # squared-error targets: their noise does not move the minimiser
  integrator: nee
  seed: 1
  cache: out/train-learned/cache
train:
  steps: 1000
  lr: 0.002                  # Adam, on the network's weights
  loss: srgb                 # squared error of sRGB after clamp, what the bench scores
  crop: 64                   # whole 64x64 images
  batch: 6
  checkpoint_every: 200
  log_every: 50
  validate_every: 100        # keep the weights with the lowest loss on the validation scenes
  seed: 0
denoise:
  levels: 5
