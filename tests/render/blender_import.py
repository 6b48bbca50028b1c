"""Run inside Blender (``blender -b --factory-startup --python tests/render/blender_import.py -- ...``):
import what ``flame render`` exported the way an artist would and report what Blender saw as
one JSON object, for tests/render/test_export_blender.py to check (Blender's Python has no numpy,
so the comparisons happen on the test's side).

Arguments after ``--``: ``report.json`` then any of ``vdb=PATH``, ``exr=PATH``, ``ply=PATH``
(repeatable), and ``render=PNG`` to render the first imported volume with Cycles (the
picture in docs/images/blender_vdb.png), through the camera of ``manifest=PATH`` (a
``flame render`` manifest.json) and with the colour ramp of ``lut=PATH`` (a JSON list of the
ramp's lookup-table rows ``[r, g, b, a]``) where they are given before it.
"""
import json
import math
import sys
import traceback

import bpy


def import_vdb(path):
    before = set(bpy.data.objects)
    bpy.ops.object.volume_import(filepath=path, files=[])
    obj = next(o for o in bpy.data.objects if o not in before)
    volume = obj.data
    loaded = volume.grids.load()
    grids = []
    for grid in volume.grids:
        ok = grid.load()
        grids.append({"name": grid.name, "data_type": grid.data_type, "channels": grid.channels,
                      "loaded": bool(ok and grid.is_loaded),
                      "matrix": [list(row) for row in grid.matrix_object]})
    return obj, {"path": path, "loaded": bool(loaded), "error": volume.grids.error_message,
                 "grids": grids, "bound_box": [list(v) for v in obj.bound_box]}


def load_exr(path):
    image = bpy.data.images.load(path)
    image.alpha_mode = "PREMUL"  # what the file holds; Blender's own float buffer is premultiplied
    width, height = image.size
    return {"path": path, "size": [width, height], "channels": image.channels,
            "is_float": image.is_float, "file_format": image.file_format,
            "colorspace": image.colorspace_settings.name,
            # bottom row first, RGBA interleaved
            "pixels": list(image.pixels[:])}


def import_ply(path):
    before = set(bpy.data.objects)
    bpy.ops.import_mesh.ply(filepath=path)
    obj = next(o for o in bpy.data.objects if o not in before)
    mesh = obj.data
    return {"path": path, "vertices": len(mesh.vertices),
            "positions": [list(v.co) for v in mesh.vertices],
            "attributes": sorted(a.name for a in mesh.attributes)}


def render_volume(obj, path, manifest=None):
    """A Cycles render of the imported flame with flamecli's emission-absorption model; with a
    render manifest, through the same camera at the same size (a side-by-side comparison)."""
    render = (manifest or {}).get("render", {})
    opacity = float(render.get("settings", {}).get("opacity", 3.0))
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.cycles.use_denoising = False  # Debian's build has no OpenImageDenoise
    width, height = render.get("size", (256, 384))
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"  # plain sRGB, as flamecli writes
    scene.render.film_transparent = False
    scene.world = bpy.data.worlds.new("black")
    scene.world.color = (0.0, 0.0, 0.0)
    # the files are y-up (as OpenVDB and Houdini are); Blender is z-up: (x, y, z) -> (x, -z, y)
    obj.rotation_euler = (math.radians(90.0), 0.0, 0.0)

    def to_blender(p):
        return (p[0], -p[2], p[1])

    # flamecli's own model (flamecli/render/colour.py): at a sample, t = the flame grid and
    # (colour, a) = the ramp's lookup table at t; extinction sigma = render.opacity * density * a
    # per metre, emission sigma * colour, no scattering.  The table comes from the test side
    # (lut=PATH, a JSON list of [r, g, b, a] rows, linear), so any ramp renders as ours does.
    lut = (manifest or {}).get("lut") or [[i / 255.0] * 3 + [1.0] for i in range(256)]
    table = bpy.data.images.new("ramp", width=len(lut), height=1, alpha=True, float_buffer=True)
    table.colorspace_settings.name = "Non-Color"
    table.alpha_mode = "CHANNEL_PACKED"  # colour and opacity are separate numbers, not premultiplied
    table.pixels[:] = [c for row in lut for c in row]
    material = bpy.data.materials.new("flame")
    material.use_nodes = True
    tree = material.node_tree
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    density = nodes.new("ShaderNodeAttribute")
    density.attribute_name = "density"
    flame = nodes.new("ShaderNodeAttribute")
    flame.attribute_name = "flame"
    # texel centres: t = 0 at the first texel's centre, 1 at the last one's
    u = nodes.new("ShaderNodeMath")
    u.operation = "MULTIPLY_ADD"
    u.inputs[1].default_value = (len(lut) - 1) / len(lut)
    u.inputs[2].default_value = 0.5 / len(lut)
    links.new(flame.outputs["Fac"], u.inputs[0])
    uv = nodes.new("ShaderNodeCombineXYZ")
    uv.inputs["Y"].default_value = 0.5
    links.new(u.outputs["Value"], uv.inputs["X"])
    ramp = nodes.new("ShaderNodeTexImage")
    ramp.image = table
    ramp.interpolation = "Linear"
    ramp.extension = "EXTEND"
    links.new(uv.outputs["Vector"], ramp.inputs["Vector"])
    sigma = nodes.new("ShaderNodeMath")
    sigma.operation = "MULTIPLY"
    sigma.inputs[1].default_value = opacity
    links.new(density.outputs["Fac"], sigma.inputs[0])
    sigma_a = nodes.new("ShaderNodeMath")
    sigma_a.operation = "MULTIPLY"
    links.new(sigma.outputs["Value"], sigma_a.inputs[0])
    links.new(ramp.outputs["Alpha"], sigma_a.inputs[1])
    absorb = nodes.new("ShaderNodeVolumeAbsorption")
    absorb.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)  # absorbs all colours alike
    links.new(sigma_a.outputs["Value"], absorb.inputs["Density"])
    emit = nodes.new("ShaderNodeEmission")
    links.new(ramp.outputs["Color"], emit.inputs["Color"])
    links.new(sigma_a.outputs["Value"], emit.inputs["Strength"])
    both = nodes.new("ShaderNodeAddShader")
    links.new(absorb.outputs["Volume"], both.inputs[0])
    links.new(emit.outputs["Emission"], both.inputs[1])
    links.new(both.outputs["Shader"], out.inputs["Volume"])
    obj.data.materials.append(material)

    camera_data = bpy.data.cameras.new("camera")
    camera = bpy.data.objects.new("camera", camera_data)
    scene.collection.objects.link(camera)
    spec = render.get("camera")
    if spec:  # flamecli's camera (flamecli/render/camera.py), in Blender's axes
        el, az = math.radians(spec["elevation"]), math.radians(spec["azimuth"])
        towards = (math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az))
        target = spec["target"]
        eye = [t + spec["distance"] * d for t, d in zip(target, towards)]
        camera.location = to_blender(eye)
        # Blender's camera looks down its -z; tilt it down by the elevation, turn by the azimuth
        camera.rotation_euler = (math.radians(90.0) - el, 0.0, az)
        camera_data.sensor_fit = "VERTICAL"
        camera_data.angle_y = math.radians(spec["fov"])
    else:
        lo = [min(v[a] for v in obj.bound_box) for a in range(3)]
        hi = [max(v[a] for v in obj.bound_box) for a in range(3)]
        centre = to_blender([(lo[a] + hi[a]) / 2 for a in range(3)])
        camera.location = (centre[0], centre[1] - 2.2 * (hi[1] - lo[1]), centre[2])
        camera.rotation_euler = (math.radians(90.0), 0.0, 0.0)
    scene.camera = camera
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    return {"path": path}


def main():
    argv = sys.argv[sys.argv.index("--") + 1:]
    report_path, items = argv[0], argv[1:]
    report = {"blender": bpy.app.version_string, "vdb": [], "exr": [], "ply": [], "errors": []}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    first_volume, manifest = None, None
    for item in items:
        kind, path = item.split("=", 1)
        try:
            if kind == "vdb":
                obj, info = import_vdb(path)
                first_volume = first_volume or obj
                report["vdb"].append(info)
            elif kind == "exr":
                report["exr"].append(load_exr(path))
            elif kind == "ply":
                report["ply"].append(import_ply(path))
            elif kind == "manifest":
                with open(path) as fh:
                    manifest = {**(manifest or {}), **json.load(fh)}
            elif kind == "lut":
                with open(path) as fh:
                    manifest = {**(manifest or {}), "lut": json.load(fh)}
            elif kind == "render":
                report["render"] = render_volume(first_volume, path, manifest)
        except Exception:
            report["errors"].append({"item": item, "traceback": traceback.format_exc()})
    with open(report_path, "w") as fh:
        json.dump(report, fh)


main()
