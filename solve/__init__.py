"""unlight solve stage: iterative inverse global illumination (Debevec et al. 2004).

Modules
-------
- :mod:`solve.io` — load and validate scene.json (before anything reaches Mitsuba)
- :mod:`solve.scene` — Mitsuba scene building (OpenCV sensor, env, sun, textured mesh)
- :mod:`solve.variant` — the one place that chooses the Mitsuba variant
- :mod:`solve.raycast` — the geometry pass: sub-pixel camera rays, sun visibility
- :mod:`solve.weights` — cos × occlusion/shadow-boundary falloff × validity
- :mod:`solve.splat` — pixel → texel footprints (the adjoint of the texture lookup)
- :mod:`solve.fill` — push-pull fill of texels no photo sees
- :mod:`solve.iterate` — the reflectance iteration
- :mod:`solve.outputs` — albedo.exr, confidence.exr, solve.json, residual maps
- :mod:`solve.api` — load, solve, relight for notebooks
- :mod:`solve.cli` — ``unlight solve``, ``unlight relight``
"""
