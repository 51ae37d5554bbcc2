"""The shared language of unlight: rigs, sessions, cameras, exposures, atomic files.

Public objects
--------------
- :func:`rigs.model.load_rig`, :class:`rigs.model.Rig` and its parts — the rig model (TOML).
- :mod:`rigs.session` — the session directory: ``session.json``, ``journal.jsonl``, ``raw/``.
- :mod:`rigs.camera` — the OpenCV pinhole camera JSON (docs/conventions.md, "Cameras").
- :mod:`rigs.exposure` — exact exposure times as fractions ("1/8000").
- :mod:`rigs.atomic` — atomic file writes (temp + fsync + rename).
- :mod:`rigs.errors` — the error hierarchy.
"""

from rigs.errors import RigError, SessionError, UnlightError
from rigs.model import BracketPlan, CameraSpec, ProbeBoard, Rig, ShutterBoxSpec, Sphere, load_rig

__all__ = [
    "BracketPlan",
    "CameraSpec",
    "ProbeBoard",
    "Rig",
    "RigError",
    "SessionError",
    "ShutterBoxSpec",
    "Sphere",
    "UnlightError",
    "load_rig",
]
