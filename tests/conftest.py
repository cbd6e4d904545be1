import os

# Headless OpenGL for every test that renders (must be set before OpenGL is imported).
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
