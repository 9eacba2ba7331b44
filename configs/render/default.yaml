# The settings `torchpt render` uses when no config is given, spelled out.
# Every key maps one-to-one onto torchpt.config.RenderConfig; unknown keys are errors.
scene: cornell
device: auto            # cpu | cuda | cuda:N | auto
resolution: null        # [W, H] or "WxH"; null keeps the scene's
render:
  spp: null             # null: the scene's ITERATIONS / render.spp
  max_depth: null       # null: the scene's DEPTH
  seed: 0
  integrator: nee       # nee (light sampling + MIS) | naive
  sort_materials: true
  compact: true
  russian_roulette: false
  rr_depth: 3
  antialias: true
  sampler: sobol         # sobol (stratified camera + first vertex) | independent
  batch_spp: null
  memory_budget_mb: null  # null: 1024 on CPU, 1/8 of GPU memory (<= 16384) on CUDA
  accel: auto
  dtype: null           # null: the scene's (float32 for scene files) | float32 | float64
  compile: false        # true: torch.compile the per-ray shading (the first batch compiles)
  limits:               # what a scene may ask for (docs/ACCURACY.md §5); raise one to allow more
    max_depth: 1024             # ray segments per path (DEPTH, render.depth, max_depth)
    max_resolution: 16384       # pixels along either side
    max_texture_pixels: 268435456  # texels of one texture (16384 x 16384), from its header
    max_triangles: 33554432     # triangles of one mesh file (2**25), from its header
    max_nesting: 64             # depth of YAML lists and mappings
    max_yaml_nodes: 100000      # YAML values in one file, aliases counted as what they repeat
output:
  out: out
  name: null
  tonemap: clamp        # clamp | reinhard | aces
  exposure: 0.0
  aovs: true
denoise: null           # null/false: off; true or a mapping of denoiser settings: on
