"""A real capture → the solver's scene.json.

The field team's data — a photogrammetry or laser-scan mesh, structure-from-motion poses
(computed here with pycolmap or imported from COLMAP, OpenSfM or Metashape), ground control
points and the calibrated session — become a validated ``scene.json`` (docs/conventions.md,
"Solve input"). The walk-through is docs/field-guide.md.

Modules
-------
- :mod:`scene.poses` — the poses folder (``POSES/<photo stem>.json`` + ``points.ply``)
- :mod:`scene.gcp` — ground control points (``gcp.csv``)
- :mod:`scene.align` — GCP triangulation, the reconstruction → world similarity, ICP
- :mod:`scene.probe` — env maps and suns into the world frame (the probe's yaw from the sun)
- :mod:`scene.build` — ``unlight scene build``: session + mesh + poses → scene.json
- :mod:`scene.cli` — ``unlight scene …`` (each sub-command lives in its own module)

Imports: ``rigs`` ← ``calibrate`` ← ``scene`` ← ``solve``.
"""
