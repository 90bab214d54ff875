"""Texture maps of a flat swatch: a base colour (and roughness) value per texel."""
