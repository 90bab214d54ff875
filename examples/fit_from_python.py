"""Fit the bundled example from Python, as `omats-fit examples/red_lacquer --out ...` does.

    .venv/bin/python examples/fit_from_python.py
"""

from pathlib import Path

from omats_fit import fit, load_capture, render_capture, write_material

capture = load_capture(Path(__file__).parent / "red_lacquer")
fitted = fit(capture)  # the type (Common or Illuminant) comes from the photos
print(fitted.kind, fitted.verdict["status"], fitted.result.values)
for name, fix in fitted.verdict["undetermined"].items():
    print(f"{name} is not fixed by these photos: {fix}")
Path("out").mkdir(exist_ok=True)
write_material("out/red_lacquer_from_python.mat", fitted.material)  # with the derived OMATS1 keys
image = render_capture(fitted.material, capture, spp=16)[0]  # the fit, drawn as the photo shows it
print("rendered", image.shape)
