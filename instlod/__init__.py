"""instlod: per-instance level of detail for scenes of many placed meshes.

The distribution has four parts, each a package of its own (``docs/architecture.md``):

* :mod:`instlod.runtime` (``runtime/``): load LOD packs, choose a level per instance, ray-trace.  What a
  renderer installs and imports; numpy, embreex and OpenImageIO only.
* :mod:`instlod.bake` (``bake/``): turn a mesh into a pack (pymeshlab, xatlas, pyrender).  Imports the
  runtime (the pack format lives with its reader), never the command or the harness.
* :mod:`instlod.harness` (``harness/``): measures what LOD settings buy and cost (``instlod bench``).
  Imports the runtime, never the bake.
* :mod:`instlod.cli` (``cli/``): the ``instlod`` command; sequences calls into the other three.

This module holds the version only, so ``import instlod`` costs nothing.
"""

__version__ = "0.3.0"
