"""``unlight demo`` (placeholder until the pipeline is assembled)."""

from rigs.stub import not_built


def register(sub):
    p = sub.add_parser("demo", help="the whole pipeline on the virtual rig → DIR/report.html")
    p.add_argument("--out", default="demo-out")
    p.add_argument("--quick", action="store_true")
    p.set_defaults(func=not_built("demo"))
