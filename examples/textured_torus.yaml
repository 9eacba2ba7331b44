# A textured mesh with a normal map under an environment map.
# The torus (examples/meshes/torus.obj, UVs from the file, tangents computed at load)
# carries a brick base colour, a brick tangent-space normal map (OpenGL convention)
# and a metallic-roughness map; the sphere carries the CACM teapot cover (credit in
# examples/textures/README.md) as its base colour on lat-long UVs.
# Render: torchpt render examples/textured_torus.yaml
name: textured_torus
camera: {eye: [0, 2.4, 4.6], lookat: [0, 0.45, 0], fov_y: 40, resolution: [384, 256]}
render: {spp: 64, depth: 6}
background: {image: textures/sky.exr}
materials:
  brick:
    type: pbr
    color: 1
    roughness: 1
    textures: {base_color: textures/brick_color.png, normal: textures/brick_normal.png,
               roughness_metallic: textures/brick_rm.png}
  cover: {type: pbr, color: 1, roughness: 0.35, textures: {base_color: textures/teapot_cacm_cover_512.jpg}}
  ground: {type: pbr, color: [0.6, 0.6, 0.6], roughness: 0.9}
objects:
  - {type: mesh, file: meshes/torus.obj, material: brick, translate: [-0.3, 0.42, 0], rotate: [0, 20, 0]}
  - {type: sphere, material: cover, translate: [1.35, 0.5, 0.9], rotate: [0, 30, 0]}
  - {type: cube, material: ground, translate: [0, -0.05, 0], scale: [12, 0.1, 12]}
