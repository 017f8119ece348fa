"""Offscreen rendering (pyrender on EGL). Import this package before anything imports OpenGL."""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
