"""The verdict of a fit with maps: each map ``constrained`` or
``underdetermined`` (:func:`map_verdict`), and the residual part of the
fit's verdict judged on the render with every fitted map (:func:`verdict_with_maps`)."""

from __future__ import annotations

#: A roughness map needs this many photos (lights or views): in one, a texel's
#: roughness trades against its colour (a brighter diffuse looks like a
#: broader highlight's tail), and only the split between the colour channels,
#: which model error and white balance blur, tells them apart (a synthetic
#: photo without either came out "constrained").
MIN_ROUGHNESS_PHOTOS = 2
#: What photo would fix a map the photos leave open.
MAP_ADVICE = {
    "base_color": "add photos under other lights or from closer, so that every texel is seen in several unclipped pixels",
    "roughness": "add photos under lights whose mirror reflections fall across the rest of the swatch (a texel's "
                 "roughness shows only in a highlight that covers it)",
}


def map_verdict(name: str, entry: dict) -> dict:
    """A map's verdict: ``constrained`` when the photos fix its median seen
    texel to the accuracy omats-fit states for the parameter
    (``_verdict.PRECISION``: its 2-sigma interval within it), else
    ``underdetermined`` with what photo would fix it; ``filled``, the
    fraction of texels no photo sees (inpainted)."""
    from ..fitting.verdict import PRECISION

    median = entry["sigma"]["median"]
    fixed = median is not None and 2 * median <= PRECISION[name]
    if name == "roughness" and (entry.get("photos") or MIN_ROUGHNESS_PHOTOS) < MIN_ROUGHNESS_PHOTOS:
        fixed = False  # in one photo a texel's roughness trades against its colour
    out = {"status": "constrained" if fixed else "underdetermined", "sigma_median": median,
           "filled": entry["coverage"]["filled"], "written": entry["written"]}
    if "fixed" in entry:
        out["fixed"] = entry["fixed"]
    if not fixed:
        out["fix"] = MAP_ADVICE[name]
    return out


def with_map_verdicts(verdict: dict, report: dict) -> dict:
    """The fit's verdict with a ``maps`` entry per map (:func:`map_verdict`):
    a map the photos leave open makes an ``ok`` fit ``underdetermined``,
    named in ``undetermined`` as ``NAME_map``."""
    verdict = dict(verdict, maps={}, undetermined=dict(verdict.get("undetermined", {})), notes=list(verdict.get("notes", [])))
    for name in MAP_ADVICE:  # every map --maps fits
        if name in report:
            entry = verdict["maps"][name] = map_verdict(name, report[name])
            if entry["status"] == "underdetermined":
                verdict["undetermined"][f"{name}_map"] = entry["fix"]
            if entry["filled"] > 0:
                verdict["notes"].append(f"{entry['filled']:.1%} of the {name} map's texels are seen by no usable pixel: filled "
                                        "from their neighbours (the report's coverage picture)")
    if verdict.get("status") == "ok" and verdict["undetermined"]:
        verdict["status"] = "underdetermined"
    return verdict



def verdict_with_maps(result, targets, renders) -> dict:
    """``result``'s verdict with its residual part (relative RMS, worst
    region, ``poor_fit``) judged on ``renders`` (the material with its maps)
    against ``targets`` (the photos), not on the uniform render of the photos
    the maps were taken out of (``result.checked``): a roughness map that
    explains the highlights is judged by them. The parameters' part is kept."""
    from ..fitting.objective import PhotoTerms
    from ..fitting.verdict import MIN_INFORMATIVE, noise_floor, residual_summary, unexplained

    verdict = dict(result.verdict)
    before = [PhotoTerms(t) for t in result.checked]
    stale = set(unexplained(residual_summary(before, result.renders), noise_floor(before)))
    terms = [PhotoTerms(t) for t in targets]
    summary, floor = residual_summary(terms, renders), noise_floor(terms)
    why = unexplained(summary, floor)
    unrefined = result.reason == "time limit" and all(v is None for v in result.uncertainty.values())
    if why or unrefined:
        status = "poor_fit"
    elif verdict.get("undetermined") or summary["informative"] < MIN_INFORMATIVE:
        status = "underdetermined"
    else:
        status = "ok"
    verdict.update(status=status, relative_rms=summary["relative_rms"], noise_floor=floor, worst=summary["worst"],
                   notes=[n for n in verdict.get("notes", []) if n not in stale] + why)
    return verdict
