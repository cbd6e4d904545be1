"""instlod.runtime: load LOD packs, choose a level per instance, ray-trace the scene.

Imports only numpy and embreex (never pymeshlab, pyrender, xatlas or trimesh), so that a renderer can
install and import it alone.
"""
from instlod.runtime.errors import InstlodError, PackFormatError, InputError
from instlod.runtime.pack import load_pack, Pack, Level, Material, FORMAT_NAME, FORMAT_VERSION

__version__ = "0.1.0"

__all__ = [
    "InstlodError", "PackFormatError", "InputError",
    "load_pack", "Pack", "Level", "Material", "FORMAT_NAME", "FORMAT_VERSION", "__version__",
]
