# The classic Cornell box: the same geometry, materials and camera framing as
# shared/scenes/cornell.txt (its FOVY 45 is fov_y 90 here: the .txt format's FOVY is
# half the vertical field of view). Resolution, spp and depth are the builtin defaults.
name: cornell
camera:
  eye: [0, 5, 10.5]
  lookat: [0, 5, 0]
  up: [0, 1, 0]
  fov_y: 90
  resolution: [384, 384]
render: {spp: 32, depth: 8}
materials:
  light:  {type: emitter, emission: [5, 5, 5]}
  white:  {type: diffuse, color: [0.98, 0.98, 0.98]}
  red:    {type: diffuse, color: [0.85, 0.35, 0.35]}
  green:  {type: diffuse, color: [0.35, 0.85, 0.35]}
  mirror: {type: mirror, color: [0.98, 0.98, 0.98]}
objects:
  - {name: light,      type: cube,   material: light,  translate: [0, 10, 0],  rotate: [0, 0, 0],  scale: [3, 0.3, 3]}
  - {name: floor,      type: cube,   material: white,  translate: [0, 0, 0],   rotate: [0, 0, 0],  scale: [10, 0.01, 10]}
  - {name: ceiling,    type: cube,   material: white,  translate: [0, 10, 0],  rotate: [0, 0, 90], scale: [0.01, 10, 10]}
  - {name: back wall,  type: cube,   material: white,  translate: [0, 5, -5],  rotate: [0, 90, 0], scale: [0.01, 10, 10]}
  - {name: left wall,  type: cube,   material: red,    translate: [-5, 5, 0],  rotate: [0, 0, 0],  scale: [0.01, 10, 10]}
  - {name: right wall, type: cube,   material: green,  translate: [5, 5, 0],   rotate: [0, 0, 0],  scale: [0.01, 10, 10]}
  - {name: sphere,     type: sphere, material: mirror, translate: [-1, 4, -1], scale: 3}
