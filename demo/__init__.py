"""unlight demo: the whole method on the virtual rig, measured against its ground truth.

Modules: :mod:`demo.cli` (the ``unlight demo`` sub-command), :mod:`demo.pipeline` (runs
every stage as the command a user would type), :mod:`demo.scene` (the solver's scene.json
from the calibrated session and the known poses), :mod:`demo.accuracy` (every number
against the virtual world), :mod:`demo.budget` (the albedo error budget's stages),
:mod:`demo.report` (the report page and the terminal summary), :mod:`demo.html` (the HTML
page builder and its check in headless Chromium).
"""
