# tiny: the YAML twin of tiny.txt
name: tiny
camera:
  eye: [0, 0, 5]
  lookat: [0, 0, 0]
  up: [0, 1, 0]
  fov_y: 60
  resolution: [64, 48]
rendr:
  spp: 4
  depth: 3
materials:
  light:
    type: emitter
    emission: [5, 5, 5]
  grey:
    type: diffuse
    color: [0.5, 0.5, 0.5]
objects:
  - type: cube
    material: light
    translate: [0, 2, 0]
    scale: [1, 0.1, 1]
  - type: sphere
    material: grey
