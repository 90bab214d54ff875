"""What a ``capture.toml`` may hold: the bounds of its numbers, and why each one."""

#: The largest capture.toml read (bytes): a light stage's hundreds of photos take a few hundred kB.
MAX_TOML_BYTES = 16 * 1024 * 1024
#: |exposure| in EV at most: 2^64 (1.8e19) is far beyond any real exposure
#: difference (starlight to sunlight is about 40 EV), so more is a typo; and
#: 2^EV overflows float64 from EV 1024 on.
MAX_EV = 64.0
#: Light quantities (W/sr, W/m^2, W/(sr m^2)) at most: the sun's radiance is
#: about 2e7 W/(sr m^2); a render of more, squared in the loss, nears float32's
#: 3.4e38.
MAX_LIGHT = 1e12
#: Coordinates (metres) at most: Mitsuba works in float32 (7 digits) and its
#: cameras see no farther than FAR_CLIP, so a larger rig cannot be rendered.
MAX_COORDINATE = 1e6
#: Lengths (metres) and scale factors at least / at most: a micrometre is
#: below what float32 resolves in a rig a few metres wide.
MIN_LENGTH, MAX_LENGTH = 1e-6, 1e6
#: Mitsuba's default far clipping distance (metres): nothing farther is seen.
FAR_CLIP = 1e4
#: Narrowest perspective field of view (degrees): long telephoto lenses reach
#: about 1 degree; below 0.01 neighbouring float32 camera rays coincide.
MIN_FOV = 0.01
#: A spot light's cone (degrees): Mitsuba's spot lights one hemisphere at most.
MAX_CUTOFF = 90.0
