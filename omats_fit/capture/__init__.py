"""A capture: ``capture.toml`` (the rig), its photos, and the fit's targets made of them."""
