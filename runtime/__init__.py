"""instlod.runtime: load LOD packs, choose a level per instance, ray-trace the scene.

Imports only numpy and embreex (never pymeshlab, pyrender, xatlas or trimesh), so that a renderer can
install and import it alone.
"""
from instlod.runtime.errors import (InstlodError, InputError, OutputError, PackFormatError, PackNotFoundError,
                                    UsageError)
from instlod.runtime.pack import load_pack, Pack, Level, Material, FORMAT_NAME, FORMAT_VERSION

from instlod import __version__

__all__ = [
    "InstlodError", "PackFormatError", "PackNotFoundError", "InputError", "OutputError", "UsageError",
    "load_pack", "Pack", "Level", "Material", "FORMAT_NAME", "FORMAT_VERSION", "__version__",
]
from instlod.runtime.camera import Camera  # noqa: E402
from instlod.runtime.lod import LodSettings  # noqa: E402
from instlod.runtime.scene import Scene, InstanceGroup  # noqa: E402
from instlod.runtime.terrain import Terrain  # noqa: E402
from instlod.runtime.trace import Hits  # noqa: E402
from instlod.runtime.render import render, RenderResult, write_image  # noqa: E402
from instlod.runtime.scenefile import load_scene_file  # noqa: E402
__all__ += ["Camera", "LodSettings", "Scene", "InstanceGroup", "Terrain", "Hits", "render", "RenderResult",
            "write_image", "load_scene_file"]
