"""A binary glTF 2.0 (GLB) writer for meshes with morph targets: a node tree (the first node the root), each
node's triangles with positions, normals, UVs, an optional `_LABEL` vertex attribute and named morph targets
(`mesh.extras.targetNames`, which Blender's importer turns into shape keys), and PNG base-colour textures.

Written here because the libraries at hand write no morph targets (trimesh) or only wrap the JSON (pygltflib):
the container is a JSON chunk and a binary chunk, each 4-byte aligned (glTF 2.0 spec, section 4.4).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class GltfNode:
    name: str
    positions: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32
    uvs: np.ndarray  # (N, 2) float32, v up (flipped to glTF's top-left origin on writing)
    triangles: np.ndarray  # (M, 3) int
    material: int  # index into the images
    parent: int | None = None
    labels: np.ndarray | None = None  # (N,) written as the float attribute _LABEL
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # name -> position offsets (N, 3)


class _Buffer:
    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, component: int, target: int | None, bounds: bool = False) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.data += raw
        self.views.append(view)
        accessor = {"bufferView": len(self.views) - 1, "componentType": component, "count": len(array), "type": kind}
        if bounds:
            accessor["min"] = np.asarray(array).min(0).astype(float).tolist()
            accessor["max"] = np.asarray(array).max(0).astype(float).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def image(self, png: bytes) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": len(png)})
        self.data += png
        return len(self.views) - 1


def write_glb(nodes: list[GltfNode], images: list[bytes], roughness: float = 0.6) -> bytes:
    """The GLB file of `nodes` (nodes[0] the root; others name their parent) with `images` (PNG bytes) as the
    base-colour textures of materials 0, 1, ..."""
    buf = _Buffer()
    meshes, gltf_nodes = [], []
    for node in nodes:
        attributes = {
            "POSITION": buf.add(node.positions.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER, bounds=True),
            "NORMAL": buf.add(node.normals.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER),
            "TEXCOORD_0": buf.add(
                np.stack([node.uvs[:, 0], 1 - node.uvs[:, 1]], 1).astype(np.float32), "VEC2", FLOAT, ARRAY_BUFFER
            ),
        }
        if node.labels is not None:
            attributes["_LABEL"] = buf.add(node.labels.astype(np.float32), "SCALAR", FLOAT, ARRAY_BUFFER)
        primitive = {
            "attributes": attributes,
            "indices": buf.add(node.triangles.astype(np.uint32).reshape(-1), "SCALAR", UINT32, ELEMENT_ARRAY_BUFFER),
            "material": node.material,
            "mode": 4,
        }
        mesh = {"name": node.name, "primitives": [primitive]}
        if node.targets:
            primitive["targets"] = [
                {"POSITION": buf.add(d.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER, bounds=True)}
                for d in node.targets.values()
            ]
            mesh["weights"] = [0.0] * len(node.targets)
            mesh["extras"] = {"targetNames": list(node.targets)}
        meshes.append(mesh)
        gltf_nodes.append({"name": node.name, "mesh": len(meshes) - 1})
    for i, node in enumerate(nodes):
        if node.parent is not None:
            gltf_nodes[node.parent].setdefault("children", []).append(i)
    image_views = [buf.image(png) for png in images]
    document = {
        "asset": {"version": "2.0", "generator": "nfe_engine"},
        "scene": 0,
        "scenes": [{"nodes": [i for i, n in enumerate(nodes) if n.parent is None]}],
        "nodes": gltf_nodes,
        "meshes": meshes,
        "materials": [
            {
                "name": f"material_{i}",
                "pbrMetallicRoughness": {
                    "baseColorTexture": {"index": i},
                    "metallicFactor": 0.0,
                    "roughnessFactor": roughness,
                },
            }
            for i in range(len(images))
        ],
        "textures": [{"source": i, "sampler": 0} for i in range(len(images))],
        "samplers": [{"magFilter": 9729, "minFilter": 9987}],
        "images": [{"bufferView": v, "mimeType": "image/png"} for v in image_views],
        "accessors": buf.accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": len(buf.data) + (-len(buf.data) % 4)}],
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = bytes(buf.data) + b"\0" * (-len(buf.data) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (
        struct.pack("<III", 0x46546C67, 2, total)
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )
