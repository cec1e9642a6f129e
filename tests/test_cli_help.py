"""Every `edgs` command's --help says what it does and, for every option, its default."""
from __future__ import annotations

import argparse
import re

import pytest

from edgs.cli import build_parser


def all_parsers(parser=None, prefix=("edgs",)):
    """(command words, parser) for edgs and every sub-command, nested ones included."""
    parser = parser or build_parser()
    yield prefix, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from all_parsers(sub, prefix + (name,))


def option_help(parser, action) -> str:
    return parser._get_formatter()._get_help_string(action) % {"default": action.default}


def test_every_option_states_its_default():
    missing = []
    for words, parser in all_parsers():
        for action in parser._actions:
            if action.help == argparse.SUPPRESS or isinstance(action, (argparse._HelpAction,
                                                                        argparse._SubParsersAction)):
                continue
            name = " ".join(words) + " " + (action.option_strings[0] if action.option_strings else action.dest)
            if not action.help:
                missing.append(f"{name}: no help")
            needs_default = action.nargs != 0 and not action.required and (action.option_strings or action.nargs == "?")
            if needs_default and "default" not in option_help(parser, action).lower():
                missing.append(f"{name}: no default in '{action.help}'")
    assert not missing, "\n".join(missing)


def test_every_command_help_says_what_it_does(capsys):
    for words, parser in all_parsers():
        if len(words) == 1:
            continue
        with pytest.raises(SystemExit):
            build_parser().parse_args(list(words[1:]) + ["--help"])
        text = capsys.readouterr().out
        description = text.split("\n\n")[1].strip()
        assert description and not description.startswith(("positional", "options")), (words, text[:300])
        assert parser.description and parser.description.split()[0] in text


def test_training_flags_state_the_trainconfig_defaults():
    """`edgs train` flags default to None ("not given": --config or TrainConfig decides); their help states
    TrainConfig's value, and leaving them out gives exactly that value."""
    from edgs.init.config import InitConfig
    from edgs.train.commands import config_from_args
    from edgs.train.config import TrainConfig

    d, e = TrainConfig(), InitConfig()
    expected = {"--steps": d.steps, "--seed": d.seed, "--device": d.device, "--background": d.background,
                "--init": d.init.method, "--strategy": d.strategy.name, "--checkpoint-every": d.checkpoint_every,
                "--eval-every": d.eval.every, "--init-refs": e.num_references, "--init-samples": e.samples_per_reference,
                "--init-workers": e.workers}
    parser = dict(all_parsers())[("edgs", "train")]
    by_flag = {a.option_strings[0]: a for a in parser._actions if a.option_strings}
    for flag, value in expected.items():
        stated = re.search(r"\(default: (-?\w+)", by_flag[flag].help).group(1)
        assert stated == str(value), (flag, stated, value)
    args = build_parser().parse_args(["train", "scene", "--out", "run"])
    assert config_from_args(args) == TrainConfig(scene="scene", out="run")
    args = build_parser().parse_args(["train", "scene", "--out", "run", "--init-refs", "7", "--init-samples", "50"])
    assert config_from_args(args).init.edgs == {"num_references": 7, "samples_per_reference": 50}
    args = build_parser().parse_args(["train", "scene", "--out", "run", "--init-workers", "3",
                                      "--init-cluster", "tcp://h:8786"])
    assert config_from_args(args).init.edgs == {"workers": 3, "cluster": "tcp://h:8786"}
    args = build_parser().parse_args(["run", "photos", "--out", "run", "--init-workers", "2"])
    assert (args.init_workers, args.init_cluster) == (2, None)  # edgs run takes them too
