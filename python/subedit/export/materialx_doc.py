"""The MaterialX document of an OpenPBR export: the same networks as the USD layer, for MaterialX hosts.

Nodes are looked up in MaterialX's own data libraries (node name and type of each ``ND_`` id), so
the document names only what the installed library defines, and it is validated against that
library (``Document.validate``) after a round trip through its XML text: what is checked is what
is written. The library is the document's *data library* (``Document.setDataLibrary``), not imported
into it, so validation checks the document's own elements against it (the same findings) without
validating the library's 800 node definitions again on every export (0.25 s).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import MaterialX as mx

from ..errors import InputError
from ..io import atomic
from .networks import Network

#: MaterialX's definition files, within each of its data library folders: every library's node definitions
#: and the surface shaders (``open_pbr_surface``), without the per-target implementations and node graphs
#: that shader generators need and a document's validation does not (two thirds of the loading time).
DEFINITION_FILES = ("*/*_defs.mtlx", "bxdf/*.mtlx")


@functools.cache
def standard_library() -> mx.Document:
    """MaterialX's node definitions (standard nodes, ``open_pbr_surface``), loaded once; the whole data
    library where its folders do not hold :data:`DEFINITION_FILES`."""
    library = mx.createDocument()
    search = mx.getDefaultDataSearchPath()
    folders = [Path(search.find(mx.FilePath(folder)).asString()) for folder in mx.getDefaultDataLibraryFolders()]
    files = [path for folder in folders for pattern in DEFINITION_FILES for path in sorted(folder.glob(pattern))]
    if not files:
        mx.loadLibraries(mx.getDefaultDataLibraryFolders(), search, library)
    for path in files:
        mx.loadLibrary(mx.FilePath(str(path)), library)
    return library


def _nodedef(node_id: str) -> mx.NodeDef:
    nodedef = standard_library().getNodeDef(node_id)
    if nodedef is None:
        raise InputError(f"MaterialX {mx.getVersionString()} has no node definition {node_id}")
    return nodedef


def _set(node: mx.Node, name: str, kind: str, value) -> None:
    if kind == "color3":
        node.setInputValue(name, mx.Color3(*(float(v) for v in value)), kind)
    elif kind == "filename":
        node.setInputValue(name, str(value), kind)
    else:
        node.setInputValue(name, value, kind)


def add_material(doc: mx.Document, name: str, network: Network) -> mx.Node:
    """Add ``network`` as a surface shader and a ``surfacematerial`` named ``name`` to ``doc``."""
    shader_def = _nodedef(network.shader_id)
    shader = doc.addNode(shader_def.getNodeString(), f"{name}_{network.shader}", shader_def.getType())
    shader.setNodeDefString(network.shader_id)
    for key, (kind, value) in network.constants.items():
        _set(shader, key, kind, value)
    st = None
    if network.texcoord is not None:
        reader_name, reader_id, _, inputs = network.texcoord
        reader_def = _nodedef(reader_id)
        st = doc.addNode(reader_def.getNodeString(), f"{name}_{reader_name}", reader_def.getType())
        st.setNodeDefString(reader_id)
        for key, (kind, value) in inputs.items():
            _set(st, key, kind, value)
    for tex in network.textures:
        tex_def = _nodedef(tex.node_id)
        node = doc.addNode(tex_def.getNodeString(), f"{name}_{tex.node}", tex_def.getType())
        node.setNodeDefString(tex.node_id)
        file_input = node.setInputValue(tex.file_input, tex.asset, "filename")
        if tex.color_space:
            file_input.setColorSpace(tex.color_space)
        for key, (kind, value) in tex.node_inputs.items():
            _set(node, key, kind, value)
        if st is not None:
            node.addInput("texcoord", "vector2").setConnectedNode(st)
        shader.addInput(tex.input, tex.type).setConnectedNode(node)
    return doc.addMaterialNode(name, shader)


def document(materials: dict[str, Network]) -> mx.Document:
    """A document with one material per entry (name -> network)."""
    doc = mx.createDocument()
    for name, network in materials.items():
        add_material(doc, name, network)
    return doc


def validate_text(text: str, where: str = "MaterialX document") -> None:
    """Parse ``text`` and validate it against the standard library; :class:`InputError` says why not."""
    doc = mx.createDocument()
    try:
        mx.readFromXmlString(doc, text)
    except mx.Exception as exc:
        raise InputError(f"{where}: does not parse ({exc})") from exc
    doc.setDataLibrary(standard_library())
    valid, message = doc.validate()
    if not valid:
        raise InputError(f"{where}: invalid MaterialX ({' '.join(message.split())[:300]})")


def write_document(doc: mx.Document, path: str | os.PathLike) -> Path:
    """Validate ``doc`` and write it as ``.mtlx`` atomically; return the path."""
    path = Path(path)
    text = mx.writeToXmlString(doc)
    validate_text(text, str(path))
    with atomic.replace_file(path, "MaterialX document") as tmp:
        tmp.write_text(text)
    return path
