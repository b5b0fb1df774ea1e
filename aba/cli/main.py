"""The ``aba`` command line: the user's commands, and the groups of whatever installed package
offers them under the ``aba.commands`` entry points (the lab's ``lab`` and ``bench``). Each
command has ``--help``; usage errors exit with code 2."""

from __future__ import annotations

from importlib.metadata import entry_points

import typer

from aba.cli import data, experiments, expert, lerobot, system, train
from aba.credentials import command as credentials
from aba.tools import cli as tools
from services.sim import commands as sim_commands

app = typer.Typer(
    name="aba",
    help="Adapting by Analogy: OOD generalisation of a visuomotor diffusion policy through expert functional "
         "correspondences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
#: (panel, commands) in the order ``aba --help`` lists them
USER_COMMANDS = {
    "Run the system": {"up": system.up, "hub": system.hub, "rollout": experiments.rollout, "demo": experiments.demo,
                       "expert": expert.expert},
    "Watch it": {"monitor": tools.monitor, "record": tools.record, "replay": tools.replay},
    "Data and policies": {"collect": sim_commands.collect, "train": train.train, "bank": data.bank},
    "Deploy": {"credentials": credentials},
}
for _panel, _commands in USER_COMMANDS.items():
    for _name, _fn in _commands.items():
        app.command(_name, rich_help_panel=_panel)(_fn)
app.add_typer(lerobot.app, name="lerobot", rich_help_panel="Data and policies")


def add_plugins(root: typer.Typer) -> list[str]:
    """Add every installed ``aba.commands`` group (name → a Typer app) to ``root``; their names."""
    names = []
    for ep in sorted(entry_points(group="aba.commands"), key=lambda e: e.name):
        root.add_typer(ep.load(), name=ep.name, rich_help_panel="Measure (developers)")
        names.append(ep.name)
    return names


add_plugins(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
