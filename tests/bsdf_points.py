"""Parameter points shared by the BSDF and texture tests (imported by name:
pytest puts this folder on ``sys.path``)."""

#: A material with every lobe, away from every bound.
INTERIOR = {
    "base_color": (0.7, 0.4, 0.2),
    "metallic": 0.3,
    "roughness": 0.35,
    "clearcoat": 0.6,
    "clearcoat_roughness": 0.25,
    "sheen": 0.7,
    "sheen_color": (0.9, 0.6, 0.5),
    "sheen_roughness": 0.45,
}
#: The parameters that are RGB colours.
COLORS = ("base_color", "sheen_color")
