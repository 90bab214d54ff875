#!/bin/sh
# Blender as a Python module (the `bpy` wheel) in its own virtual environment:
# it pins its own NumPy and must not share omats-fit's venv. Idempotent.
# bpy 5.0.x is the newest release built for Python 3.11 (later ones need 3.13).
set -e
here=$(cd "$(dirname "$0")" && pwd)
venv="$here/.venv-bpy"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -c "import bpy" 2>/dev/null || "$venv/bin/pip" install --quiet "bpy==5.0.*" OpenEXR numpy
"$venv/bin/python" -c "import bpy; print('bpy', bpy.app.version_string)"
