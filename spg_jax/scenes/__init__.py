"""Built-in scene files (TOML) and helpers for overriding them."""


def square_plate(half_width: float, thickness: float = 1.5e-3) -> dict:
    """Scene overrides (``load_scene(..., overrides=...)``) that replace the geometry by a square
    plate [-L, L]^2 x [-thickness, 0] (m) and its boundary conditions by clamps on the four
    lateral faces: the ``drilling`` scene's geometry before it became the whole disk."""
    L = float(half_width)
    clamps = [{"name": f"clamp_{axis}_{side}", "set": {"plane": {"axis": axis, "value": v}}, "fixed": ["x", "y", "z"]}
              for axis in ("x", "y") for side, v in (("lo", -L), ("hi", L))]
    return {"geometry.shape": "box", "geometry.lo": [-L, -L, -float(thickness)], "geometry.hi": [L, L, 0.0],
            "bc": clamps}
