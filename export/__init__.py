"""instlod.export: packs and scenes as glTF 2.0 for engines that know nothing of instlod (``docs/export.md``).

* :func:`export_pack`: one pack -> one node with ``MSFT_lod`` (the coarser levels and the imposter quad,
  in order) and ``MSFT_screencoverage`` for a stated reference view (:class:`Reference`), the imposter's
  atlases as images described in the node's extras.
* :func:`export_scene`: a scene file -> its instances at the levels selected for its camera, one mesh per
  (pack, level), instanced with ``EXT_mesh_gpu_instancing`` (or plain nodes).
* ``compress=True``: geometry (and instance data) with ``EXT_meshopt_compression``.

The runtime's reader opens every pack, so an untrusted pack is checked (``load_pack`` and every array's
checks) before anything is written; outputs are written whole or not at all.  This part imports the
runtime and numpy (meshoptimizer for ``compress``), never the bake.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from instlod.export.coverage import Reference
from instlod.runtime import __version__
from instlod.runtime.errors import OutputError, UsageError, os_reason

__all__ = ["Reference", "export_pack", "export_scene", "OUTPUT_SUFFIXES"]

#: What ``-o`` may end in: a binary glTF, or a JSON glTF with its ``.bin`` and PNG images beside it.
OUTPUT_SUFFIXES = (".glb", ".gltf")

Step = Callable[[str, int, int], None]


def _document(out: Path, compress: bool):
    from instlod.export.gltf import Document  # noqa: PLC0415

    suffix = out.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise UsageError(f"-o {out}: the output must end in .glb or .gltf")
    return Document(binary=suffix == ".glb", stem=out.stem, compress=compress, generator=f"instlod {__version__}")


def _write(doc, out: Path) -> list[Path]:
    try:
        return doc.write(out)
    except OSError as err:
        raise OutputError(f"{out}: cannot write the glTF ({os_reason(err)})") from err


def export_pack(pack, out, *, reference: Reference = Reference(), compress: bool = False,
                step: Step | None = None, limits=None) -> dict:
    """Write ``pack`` (a path, opened within ``limits``: :class:`instlod.runtime.limits.Limits`, default
    the reader's; or an opened :class:`~instlod.runtime.pack.Pack`) as glTF to ``out``.

    Every level's arrays are read (and checked by the pack reader) before anything is written.  Returns
    the figures: ``input``, ``output``, ``files``, ``bytes`` (all files), ``levels`` (triangles per
    level of the ``MSFT_lod`` chain: every level, or for a partial pack those it holds; the imposter
    quad last when there is one), ``screen_coverage``, ``reference``, ``compress``,
    ``seconds``.  Raises :class:`~instlod.runtime.errors.PackFormatError` for a bad pack,
    :class:`~instlod.runtime.errors.OutputError` when ``out`` cannot be written,
    :class:`~instlod.runtime.errors.UsageError` for an ``out`` that is neither ``.glb`` nor ``.gltf``.
    """
    from instlod.export.packs import PackMeshes, lod_node  # noqa: PLC0415
    from instlod.runtime.pack import Pack, load_pack  # noqa: PLC0415

    t0 = time.perf_counter()
    out = Path(out)
    doc = _document(out, compress)
    pack = pack if isinstance(pack, Pack) else load_pack(pack, limits=limits)
    tick = step or (lambda label, done, total: None)
    name = Path(pack.path).stem
    meshes = PackMeshes(doc, pack, name)
    chain = meshes.chain  # every level and the imposter; for a partial pack, what it holds
    n = len(chain)
    for done, level in enumerate(chain):
        tick(f"{name}: level {level}" if level < meshes.levels else f"{name}: imposter", done, n)
        meshes.mesh(level)
    root = lod_node(doc, meshes, reference)
    extras = doc.json["nodes"][root]["extras"]
    doc.json["extras"] = {"instlod": {"generator": f"instlod {__version__}", "kind": "pack",
                                      "reference": reference.to_json(),
                                      "screen_coverage": "MSFT_screencoverage: the bounding sphere's projected "
                                                         "disc over the screen's area where the next level takes "
                                                         "over by the runtime's rule, for this reference "
                                                         "(docs/export.md)"}}
    tick("write", n, n)
    files = _write(doc, out)
    levels = [pack.levels[c].triangles if c < meshes.levels else 2 for c in chain]
    return {"input": str(pack.path), "output": str(out), "files": [str(f) for f in files],
            "bytes": sum(f.stat().st_size for f in files), "levels": levels,
            "screen_coverage": extras["MSFT_screencoverage"], "reference": reference.to_json(),
            "compress": compress, "seconds": {"total": round(time.perf_counter() - t0, 4)}}


def export_scene(scene_file, out, *, instancing: bool = True, compress: bool = False, arrangement: str | None = None,
                 step: Step | None = None, limits=None) -> dict:
    """Write the scene file ``scene_file``'s instances at the levels its camera selects as glTF (the
    scene file and its packs read within ``limits``, as ``instlod render`` reads them).

    Returns the figures of :func:`instlod.export.scenes.export_scene_document` plus ``input``,
    ``output``, ``files``, ``bytes``, ``instancing``, ``compress``, ``seconds``.  Raises
    :class:`~instlod.runtime.errors.InputError` for a bad scene file (a missing pack among them),
    :class:`~instlod.runtime.errors.PackFormatError` for a pack whose arrays are bad, and as
    :func:`export_pack` for the output.
    """
    from instlod.export.scenes import export_scene_document  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    t0 = time.perf_counter()
    out = Path(out)
    doc = _document(out, compress)
    sf = load_scene_file(scene_file, arrangement=arrangement, limits=limits)
    figures = export_scene_document(sf, doc, instancing=instancing, step=step)
    figures.pop("root")
    doc.json["extras"] = {"instlod": {"generator": f"instlod {__version__}", "kind": "scene",
                                      "scene": Path(scene_file).name, "instancing": instancing,
                                      "instances_per_level": figures["instances_per_level"],
                                      "instances_per_pack_level": figures["instances_per_pack_level"],
                                      "culled": figures["culled"], "plan_misses": figures["plan_misses"]}}
    files = _write(doc, out)
    return {"input": str(scene_file), "output": str(out), "files": [str(f) for f in files],
            "bytes": sum(f.stat().st_size for f in files), **figures, "instancing": instancing,
            "compress": compress, "seconds": {"total": round(time.perf_counter() - t0, 4)}}
