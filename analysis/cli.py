"""``psirl compare`` and ``psirl experiment NAME``: the experiments as commands of the ``psirl`` CLI.

psirl does not import analysis/ (design.md section 2): these commands reach the CLI through the
``psirl.commands`` entry-point group declared in ``pyproject.toml``; each entry is a function
``register(commands, parents)`` that adds a sub-command to the CLI's sub-parsers, with ``populate=`` so that
its options (and the experiment modules, which import JAX) load only when the command is chosen.
"""

from __future__ import annotations

import importlib

#: ``psirl experiment NAME`` -> the driver module.
EXPERIMENTS = {
    "recovery": "psirl.analysis.recovery",
    "robustness": "psirl.analysis.robustness",
    "hyperparameter": "psirl.analysis.hyperparameter",
    "transfer": "psirl.analysis.transfer",
    "gym": "psirl.analysis.gym",
    "restarts": "psirl.analysis.restarts",
    "intentions": "psirl.analysis.intentions",
    "levine": "psirl.analysis.levine",
    "bounds": "psirl.analysis.bounds",
    "active": "psirl.analysis.active",
    "robust": "psirl.analysis.robust",
}


def _add_experiment_options(parser, command) -> None:
    """Give ``parser`` the options of an experiment's :class:`psirl.analysis.driver.ExperimentCommand` and
    make it run that experiment (the CLI already has ``--quiet``)."""
    command.add_arguments(parser, quiet=False)
    parser.set_defaults(command=command.main_from_args)


def register_compare(commands, parents) -> None:
    def populate(parser) -> None:
        from psirl.analysis import compare

        parser.description = compare.COMMAND.summary
        _add_experiment_options(parser, compare.COMMAND)

    # the options (and the experiment modules, which import JAX) load only when the command is chosen
    commands.add_parser(
        "compare",
        parents=parents,
        help="the main job: every method on the paper's setting, with a report (quick; --full)",
        populate=populate,
    )


def register_experiment(commands, parents) -> None:
    def populate(parser) -> None:
        names = parser.add_subparsers(dest="experiment", metavar="NAME", required=True)
        for name, module_name in EXPERIMENTS.items():
            command = importlib.import_module(module_name).COMMAND
            _add_experiment_options(names.add_parser(name, parents=parents, help=command.summary), command)

    commands.add_parser(
        "experiment",
        parents=parents,
        help="run one experiment (recovery, robustness, hyperparameter, transfer, gym, restarts, intentions, levine, "
        "bounds, active, robust) "
        "and write its report",
        description="Run one of the paper's experiments (or the transfer experiment); quick by default.",
        populate=populate,
    )
