# PBR showcase: the glTF metallic-roughness model on a grid of spheres under an HDR sky.
# Top row: metals (metallic 1), bottom row: dielectrics (metallic 0); roughness grows
# to the right: 0.05, 0.25, 0.5, 0.75, 1.0. Floor: sRGB checker texture (base colour).
# Render: torchpt render examples/pbr_showcase.yaml
name: pbr_showcase
camera: {eye: [0, 2.2, 7.5], lookat: [0, 1.1, 0], fov_y: 38, resolution: [480, 240]}
render: {spp: 64, depth: 6}
background: {image: textures/sky.exr, scale: 1.0}
materials:
  floor: {type: pbr, color: 1, roughness: 0.8, textures: {base_color: textures/checker.png}}
  m0: {type: pbr, color: [1.0, 0.71, 0.29], metallic: 1, roughness: 0.05}
  m1: {type: pbr, color: [1.0, 0.71, 0.29], metallic: 1, roughness: 0.25}
  m2: {type: pbr, color: [1.0, 0.71, 0.29], metallic: 1, roughness: 0.5}
  m3: {type: pbr, color: [1.0, 0.71, 0.29], metallic: 1, roughness: 0.75}
  m4: {type: pbr, color: [1.0, 0.71, 0.29], metallic: 1, roughness: 1.0}
  d0: {type: pbr, color: [0.1, 0.3, 0.8], roughness: 0.05}
  d1: {type: pbr, color: [0.1, 0.3, 0.8], roughness: 0.25}
  d2: {type: pbr, color: [0.1, 0.3, 0.8], roughness: 0.5}
  d3: {type: pbr, color: [0.1, 0.3, 0.8], roughness: 0.75}
  d4: {type: pbr, color: [0.1, 0.3, 0.8], roughness: 1.0}
objects:
  - {type: cube, material: floor, translate: [0, -0.05, 0], scale: [14, 0.1, 10]}
  - {type: sphere, material: m0, translate: [-2.4, 1.75, -0.5]}
  - {type: sphere, material: m1, translate: [-1.2, 1.75, -0.5]}
  - {type: sphere, material: m2, translate: [0, 1.75, -0.5]}
  - {type: sphere, material: m3, translate: [1.2, 1.75, -0.5]}
  - {type: sphere, material: m4, translate: [2.4, 1.75, -0.5]}
  - {type: sphere, material: d0, translate: [-2.4, 0.55, 0.5]}
  - {type: sphere, material: d1, translate: [-1.2, 0.55, 0.5]}
  - {type: sphere, material: d2, translate: [0, 0.55, 0.5]}
  - {type: sphere, material: d3, translate: [1.2, 0.55, 0.5]}
  - {type: sphere, material: d4, translate: [2.4, 0.55, 0.5]}
