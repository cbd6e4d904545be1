"""instlod.bake: turn a mesh into a LOD pack (pymeshlab, xatlas, pyrender, OpenImageIO).

Heavy libraries are imported by the modules that need them, not here, so that `import instlod.bake`
stays cheap and the CLI starts fast.
"""
