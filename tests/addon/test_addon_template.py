"""Import Mesh with Topology Template in headless Blender (issue 25): Anny's quads, one UV layer, the 52 ARKit shape
keys, vertex groups per part, eyes and covering parts parented to the head; jawOpen opens the mouth and moves nothing
above the nose; Apply Edit re-fits the template in place, keeping the objects, the user's shape key and key values."""

from .test_addon import _session, addon_zip  # noqa: F401  (addon_zip: the built extension, a fixture)

ARKIT_52 = 52


def test_import_template_jaw_open_and_apply_edit_keep_shape_keys(addon_zip, tmp_path):  # noqa: F811
    r = _session(addon_zip, tmp_path, "default", script="template_session.py")
    assert r["defaults"] == ["SCULPT", True]  # the sculpt stays the default
    mesh_row = r["panel"][r["panel"].index("mesh_topology") :]
    assert mesh_row[:3] == ["mesh_topology", "mesh_parts", "mesh_resolution"]

    first, bundle = r["first"], r["bundle"]
    assert first["topology"] == "template" and first["name"] == "Face 3"
    assert bundle["parts"][:3] == ["head", "eye.L", "eye.R"]
    # Anny's quads kept as quads, one UV layer, smooth, a Principled BSDF with the packed template texture
    quads, k = bundle["head_faces"]
    assert k == 4 and first["loops"] == {"4": quads}
    assert first["uv_layers"] == 1 and first["smooth"]
    assert first["material"][1] and first["texture"][1] == [256, 256] and first["texture"][2]
    assert r["positions_error_m"] < 1e-5 and 0.1 < r["height_m"] < 0.4  # metres, Blender's axes
    # the 52 ARKit keys over a Basis, and a vertex group per part label
    assert first["reference_key"] == "Basis" and len(first["keys"]) == ARKIT_52 == len(set(first["keys"]))
    assert first["keys"] == bundle["key_names"] and {"jawOpen", "mouthSmileLeft", "eyeBlinkLeft"} <= set(first["keys"])
    assert r["key_values"] == [0.0]  # imported neutral (Blender 5.0 adds a shape key at 1)
    assert {"skin", "nose", "lip", "ear", "brow"} <= set(first["groups"])
    assert r["back_vertices"] > 100 and r["keys_back_of_head_m"] < 1e-6  # the keys deform the face only
    # the eyes and the covering parts: objects of their own, parented to the head where it is
    children = first["children"]
    assert sorted(c["part"] for c in children.values()) == sorted(bundle["parts"][1:])
    for name, child in children.items():
        assert name == f"Face 3 {child['part']}" and child["world_is_head"]
        if child["part"].startswith("eye"):
            assert child["loops"] == [4] and child["groups"] == ["eye"] and child["material"] == first["material"][0]
            assert child["keys"] and all(key.startswith("eye") for key in child["keys"])
        else:
            assert child["loops"] == [3] and child["groups"] == [child["part"]] and child["material"] == "Face 3 sculpt"

    # jawOpen at 1: the mouth opens (the lower lip goes down), nothing above the nose or in the eyes moves
    jaw = r["jaw"]
    assert jaw["lower_lip_down_m"] > 0.005 and jaw["by_label_m"]["lip"] > 0.005 and jaw["by_label_m"]["mouth"] > 0.005
    assert jaw["moved_top_z"] <= jaw["nose_top_z"] < jaw["head_top_z"]
    assert all(jaw["by_label_m"][part] < 0.001 for part in ("brow", "ear") if part in jaw["by_label_m"])
    assert max(jaw["eyes_m"]) < 1e-6

    # Apply Edit re-fitted the template and updated the same objects in place
    after, a = r["after"], r["after_apply"]
    assert r["edited"] and a["same_head"] and a["pointers_kept"]["head"] and all(a["pointers_kept"].values())
    assert a["head_matrix_kept"] and a["modifiers"] == ["SUBSURF"]
    assert {p: a["materials"][p] for p in a["materials_before"] if p in a["materials"]} == {
        p: m for p, m in a["materials_before"].items() if p in a["materials"]
    }
    assert after["keys"][:ARKIT_52] == first["keys"] and after["keys"][ARKIT_52:] == ["MyKey"]
    assert abs(a["values"]["MyKey"] - 0.3) < 1e-6 and abs(a["values"]["mouthSmileLeft"] - 0.7) < 1e-6
    assert a["basis_error_m"] < 1e-5 and a["vertices_error_m"] < 1e-5 and a["jaw_key_error_m"] < 1e-5  # the new fit
    assert a["user_delta_error_m"] < 1e-5  # the user's key re-based on the new basis
    assert after["loops"] == first["loops"] and after["uv_layers"] == 1 and set(first["groups"]) <= set(after["groups"])
    assert len(a["images"]) == len(set(a["images"])) and "Face 3 template" in after["material"][0]
    assert all(child["world_is_head"] for child in after["children"].values())


def test_template_update_in_place_on_small_bundles(addon_zip, tmp_path):  # noqa: F811
    """No engine: bundles written by the session. A head replacing another object takes its place; a re-fit keeps
    the objects, the user's key (re-based), values, modifiers, materials and children; parts come and go."""
    r = _session(addon_zip, tmp_path, "default", script="template_update_session.py")
    rep = r["replaced"]
    assert rep["name"] == "Face 1" and rep["location"] == [1.0, 2.0, 0.0] and rep["loops"] == [4]
    assert rep["lamp_parent"] == "Face 1" and rep["lamp_world_kept"]  # the user's child, where it was
    assert rep["parts"] == ["eye.L", "hair", "hat", "head"] and all(rep["children_world"])
    assert rep["key_values"] == [0.0]
    u = r["updated"]
    assert u["same_head"] and u["kept"] == {"head": True, "eye.L": True, "hair": True}
    assert u["parts"] == ["eye.L", "glasses", "hair", "head"] and u["hat_gone"]
    assert u["keys"] == ["Basis", "jawOpen", "Smirk"] and [round(x, 6) for x in u["values"][:2]] == [0.4, 0.8]
    assert u["basis_error"] < 1e-6 and u["mesh_error"] < 1e-6 and u["smirk_offset_error"] < 1e-6
    assert u["hair_faces"] == 7 and u["hair_modifiers"] == ["SOLIDIFY"] and u["hair_mesh_name"] == "Face 1 hair"
    assert u["hair_material"] == u["glasses_material"] == "My hair"  # the sculpt material, kept and shared
    assert u["feather_parent"] == "Face 1" and u["feather_world_kept"]  # the lost hat's child goes to the head
    assert u["glasses_world_is_head"]
    assert abs(u["template_pixel"] - 0.75) < 0.02  # the new texture
    assert u["images"] == u["old_images"] == ["NFE Face 1 sculpt", "NFE Face 1 template"]  # replaced, not added
    assert u["groups"] == ["lip", "skin"]
    assert r["no_parts"] == ["eye.L", "head"]
