"""OMATS1 -> OMATS2 conversion by rendering: the reference rig, the refit, batches, and the
public ``convert``."""
