"""From a material to Mitsuba plugins, the renderer a fit uses, and rendering a capture."""
