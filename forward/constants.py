"""Constants of the OMATS2 model that the ``omats2`` plugin and the deferred
renderer share. Importing this module needs no Mitsuba variant (the plugin's
module does: it subclasses the variant's classes)."""

#: Smallest GGX ``alpha = roughness**2``; roughness 0 would make D a delta.
#: It is also the floor of ``mi.MicrofacetDistribution``, used for sampling.
ALPHA_MIN = 1e-4

#: Normal-incidence Fresnel reflectance of the base dielectric and of the
#: coat: IOR 1.5, the glTF default.
F0_DIELECTRIC = 0.04
