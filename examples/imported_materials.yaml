# Meshes that bring their own materials. meshes/crate.obj names meshes/crate.mtl, whose
# brick (colour and normal maps) and gold materials map onto pbr (docs/scenes.md has the
# table). The left crate keeps the file's materials (no `material`, or material:
# from_file); the right one is the same file under the scene's clay material.
# Render: torchpt render examples/imported_materials.yaml
name: imported_materials
camera: {eye: [0, 1.7, 4.2], lookat: [0, 0.45, 0], fov_y: 38, resolution: [384, 256]}
render: {spp: 64, depth: 6}
background: {image: textures/sky.exr}
materials:
  ground: {type: pbr, color: 0.6, roughness: 0.9}
  clay: {type: diffuse, color: [0.8, 0.5, 0.4]}
objects:
  - {type: mesh, file: meshes/crate.obj, translate: [-0.8, 0.5, 0], rotate: [0, 25, 0], name: crate}
  - {type: mesh, file: meshes/crate.obj, material: clay, translate: [0.8, 0.5, 0], rotate: [0, -20, 0],
     name: clay_crate}
  - {type: cube, material: ground, translate: [0, -0.05, 0], scale: [12, 0.1, 12]}
