# The Cornell box with a mirror sphere, a glass sphere and a rotated diffuse box:
# the same geometry, materials and camera framing as shared/scenes/cornell_spheres.txt
# (FOVY 45 there = fov_y 90 here). Resolution, spp and depth are the builtin defaults.
name: cornell-spheres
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
  glass:  {type: dielectric, ior: 1.5, color: [1, 1, 1]}
objects:
  - {name: light,       type: cube,   material: light,  translate: [0, 10, 0],      rotate: [0, 0, 0],  scale: [3, 0.3, 3]}
  - {name: floor,       type: cube,   material: white,  translate: [0, 0, 0],       rotate: [0, 0, 0],  scale: [10, 0.01, 10]}
  - {name: ceiling,     type: cube,   material: white,  translate: [0, 10, 0],      rotate: [0, 0, 90], scale: [0.01, 10, 10]}
  - {name: back wall,   type: cube,   material: white,  translate: [0, 5, -5],      rotate: [0, 90, 0], scale: [0.01, 10, 10]}
  - {name: left wall,   type: cube,   material: red,    translate: [-5, 5, 0],      rotate: [0, 0, 0],  scale: [0.01, 10, 10]}
  - {name: right wall,  type: cube,   material: green,  translate: [5, 5, 0],       rotate: [0, 0, 0],  scale: [0.01, 10, 10]}
  - {name: mirror ball, type: sphere, material: mirror, translate: [-1, 4, -1],     scale: 3}
  - {name: glass ball,  type: sphere, material: glass,  translate: [2, 2, 1.5],     scale: 3}
  - {name: box,         type: cube,   material: white,  translate: [2.5, 1.5, -2.5], rotate: [0, 25, 0], scale: [2.5, 3, 2.5]}
