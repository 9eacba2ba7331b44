# A cleaner render of the mirror + glass Cornell box, denoised.
scene: cornell-spheres
resolution: [512, 512]
render:
  spp: 256
  max_depth: 8
  russian_roulette: true
  rr_depth: 4
output:
  out: out
  tonemap: aces
denoise:
  levels: 5
