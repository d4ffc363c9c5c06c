"""``python -m sfm_cli`` is the ``sfm`` command."""

from .cli import app

app(prog_name="sfm")
