"""The CLI restates no default or choice list: each option equals the library's own.

The `kpgen` command imports the library lazily, so that `kpgen --help` starts in a tenth of a
second; its options therefore spell out defaults and choices, and this test holds them to the
settings dataclasses, function signatures and constants they stand for.
"""

import dataclasses
import inspect

import click
import pytest

from kpgen.cli.main import main
from kpgen.datasets.analysis.fit_config import fit_config
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.synth import holefill
from kpgen.datasets.synth.generate import Job
from kpgen.keypoints.detect import DETECTORS
from kpgen.keypoints.job import JobSettings
from kpgen.mesh import UNITS
from kpgen.render.renderer import GL_PLATFORMS


def command(*path) -> click.Command:
    cmd = main
    for name in path:
        cmd = cmd.commands[name]
    return cmd


def options(cmd: click.Command) -> dict:
    return {p.name: p for p in cmd.params if isinstance(p, click.Option)}


def defaults_of(source) -> dict:
    """Field or parameter name -> default of a dataclass or a function."""
    if dataclasses.is_dataclass(source):
        return {f.name: f.default for f in dataclasses.fields(source) if f.default is not dataclasses.MISSING}
    return {name: p.default for name, p in inspect.signature(source).parameters.items()
            if p.default is not inspect.Parameter.empty}


SOURCES = [  # (command path, what its defaults come from, options that must be found there)
    (("select",), JobSettings, {"n", "views", "holdout_views", "detector", "units", "seed", "image_size",
                                "radius_px", "appearance", "real_weight"}),
    (("scenes", "generate"), Job, {"shard_size", "workers", "shard_index", "num_shards", "seed", "gl"}),
    (("fill-depth",), holefill.fill_depth, {"method", "blur", "max_depth"}),
    (("shards", "from-bop"), from_bop, {"holefill", "shard_size", "workers", "shard_index", "num_shards"}),
    (("scenes", "fit-config"), fit_config, {"calibrate_scenes", "calibrate_trials", "seed", "workers"}),
]


@pytest.mark.parametrize("path, source, names", SOURCES, ids=[" ".join(p) for p, _, _ in SOURCES])
def test_option_defaults_are_the_library_defaults(path, source, names):
    cmd = command(*path)
    opts, defaults, ctx = options(cmd), defaults_of(source), click.Context(cmd)
    assert names <= set(opts) and names <= set(defaults)
    for name in set(opts) & set(defaults):
        default = opts[name].get_default(ctx, call=True)
        if opts[name].is_flag and default is None:
            default = False  # a flag not given is off
        assert default == defaults[name], f"--{name.replace('_', '-')} of {' '.join(path)}"


CHOICES = [
    (("select",), "detector", DETECTORS),
    (("select",), "units", UNITS),
    (("select",), "gl", GL_PLATFORMS),
    (("info",), "units", UNITS),
    (("scenes", "generate"), "gl", GL_PLATFORMS),
    (("fill-depth",), "method", holefill.METHODS),
    (("fill-depth",), "blur", holefill.BLURS),
    (("shards", "from-bop"), "holefill", holefill.METHODS),
]


@pytest.mark.parametrize("path, name, choices", CHOICES, ids=[f"{' '.join(p)} --{n}" for p, n, _ in CHOICES])
def test_option_choices_are_the_library_choices(path, name, choices):
    assert sorted(options(command(*path))[name].type.choices) == sorted(choices)
