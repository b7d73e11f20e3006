"""``python -m precomp`` runs the CLI."""

from precomp.cli import run

run()
