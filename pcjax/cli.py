"""What every command line shares: one-line errors, option types checked by pcjax.limits, and options declared once.

An option declared as a dataclass field (`option`: help, check, choices) is checked by `check_fields` when the
dataclass is built, and `add_field_options` generates its command-line option: train.py (pcjax.config.TrainConfig),
evaluate.py (pcjax.protocols.EvaluateOptions) and python -m pcjax.pretrain (its PretrainConfig).

Every command (train.py, evaluate.py, python -m convert, pcjax.data.build, pcjax.data.synthetic, the ablation,
the benchmarks) exits with one line on stderr when something is wrong, never a usage dump or a traceback
(docs/failures.md): a bad command line is exit status 2.
"""

import argparse
import dataclasses
import os
import typing

from pcjax import limits


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, "error: MESSAGE (PROG --help lists the options)", exit 2."""

    def error(self, message):
        self.exit(2, f"error: {message} ({self.prog} --help lists the options)\n")


def documented_parser(prog: str, doc: str) -> OneLineParser:
    """A OneLineParser for a command whose docstring is `doc`: its first paragraph the description, the whole the
    epilog of --help, shown as written."""
    return OneLineParser(
        prog=prog, description=doc.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=doc
    )


def _option_type(check, name: str):
    """argparse type: text -> number, `check(number)` raising ValueError -> argparse's one-line error."""

    def convert(text: str):
        try:
            number = int(text)
        except ValueError:
            try:
                number = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        try:
            return check(number)
        except ValueError as error:
            message = str(error)
            raise argparse.ArgumentTypeError(message.removeprefix("value ")) from None

    convert.__name__ = name  # argparse names the type in "invalid NAME value"
    return convert


def int_at_least(low: int):
    """argparse type: an integer >= low ("must be >= LOW, got V")."""
    return _option_type(lambda v: int(limits.check_number(v, "value", low=low, integer=True)), "int")


def finite_float(low=None, high=None, above=None):
    """argparse type: a float finite in float32, within the bounds given."""
    return _option_type(lambda v: float(limits.check_number(v, "value", low=low, high=high, above=above)), "float")


def image_size(text: str) -> int:
    """argparse type of --image-size: an integer crop side >= limits.MIN_IMAGE_SIZE."""
    return _option_type(lambda v: limits.image_size(v, "value"), "int")(text)


def check_outputs_apart(outputs, inputs) -> None:
    """Refuse an output path that is an input path, before any work: ValueError naming both.

    outputs, inputs: iterables of (label, path) (label: the option, e.g. "--out"); None paths are skipped. Paths
    compare after resolving symlinks (and as the same file: hard links); an output folder given with a trailing
    os.sep (one that is replaced or emptied, e.g. a run's checkpoints/) also covers every input inside it."""
    resolved = [(label, path, os.path.realpath(path)) for label, path in inputs if path is not None]
    for out_label, out in outputs:
        if out is None:
            continue
        target = os.path.realpath(out)
        folder = out.endswith(os.sep)
        for in_label, path, source in resolved:
            same = source == target or (
                os.path.exists(source) and os.path.exists(target) and os.path.samefile(source, target)
            )
            if same or (folder and source.startswith(target.rstrip(os.sep) + os.sep)):
                where = "is" if same else "holds"
                raise ValueError(f"{out_label} {out} {where} the input {in_label} {path}: choose another output")


# ------------------------------------------------------------------------ options declared once, as dataclass fields


def option(
    default=dataclasses.MISSING,
    help: str = "",
    *,
    check=None,
    choices=None,
    flag=None,
    nargs=None,
    metavar=None,
    **extra,
):
    """A dataclass field that is also a command-line option (`add_field_options`): its help, its check (value ->
    True or a message), its choices, a custom flag name, nargs ("+": a list, each element checked) and metavar;
    `extra` metadata rides along (TrainConfig's `trajectory`). No default: a required option; a list default is
    copied per instance."""
    meta = {"help": help, "check": check, "choices": choices, "flag": flag, "nargs": nargs, "metavar": metavar}
    meta.update(extra)
    if isinstance(default, list):
        return dataclasses.field(default_factory=default.copy, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def at_least(low):
    """Field check: value >= low."""
    return lambda v: v >= low or f"must be >= {low}"


def above(low):
    """Field check: value > low."""
    return lambda v: v > low or f"must be > {low}"


def flag_of(f: dataclasses.Field) -> str:
    """The command-line flag of an `option` field: --data-root for data_root."""
    return f.metadata["flag"] or "--" + f.name.replace("_", "-")


def check_fields(options) -> None:
    """ValueError naming the flag of the first field of a dataclass of `option` fields (TrainConfig, the pretraining
    config, EvaluateOptions) whose value fails its check or choices, or is a float that is not finite in float32; a
    list's check and choices apply to each of its elements."""
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        for item in value if isinstance(value, list | tuple) else [value]:
            _check_value(f, item)


def _check_value(f: dataclasses.Field, value) -> None:
    check, choices = f.metadata["check"], f.metadata["choices"]
    if value is None:
        return
    if isinstance(value, float) and not limits.finite_float32(value):  # 1e39 is infinite in float32
        raise ValueError(f"{flag_of(f)} must be a finite number, got {value!r}")
    if choices is not None and value not in choices:
        raise ValueError(f"{flag_of(f)} must be one of {', '.join(choices)}, got {value!r}")
    verdict = check(value) if check is not None else True
    if verdict is not True:
        raise ValueError(f"{flag_of(f)} {verdict}, got {value!r}")


def add_field_options(parser: argparse.ArgumentParser, cls, *, show_defaults: bool) -> None:
    """One option per `option` field of the dataclass `cls`: --x/--no-x for a bool, nargs as declared, the value type
    from the annotation (`int | None` -> int, `list[float]` -> float), required when the field has no default. The
    argparse defaults stay None, so that `given_fields` tells what was given; show_defaults appends "(default D)"
    (the field's default, unless None, empty or a bool) to the help."""
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        shown = show_defaults and f.type is not bool and default not in (None, [], dataclasses.MISSING)
        help = f.metadata["help"] + (f" (default {default})" if shown else "")
        options = {"help": help, "default": None, "dest": f.name}
        if f.metadata["choices"]:
            options["choices"] = f.metadata["choices"]
        if default is dataclasses.MISSING:
            options["required"] = True
        if f.type is bool:
            options["action"] = argparse.BooleanOptionalAction
        else:
            options["type"] = _value_type(f.type)
            options.update({key: f.metadata[key] for key in ("nargs", "metavar") if f.metadata[key]})
        parser.add_argument(flag_of(f), **options)


def given_fields(args: argparse.Namespace, cls) -> dict:
    """{field name: value} of the fields of `cls` given on the command line (parsed by `add_field_options`)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if getattr(args, f.name) is not None}


def _value_type(annotation):
    """int, float or str: the value type of a field annotation, `int | None` -> int, `list[float] | None` -> float."""
    for inner in typing.get_args(annotation):
        if inner is not type(None):
            return _value_type(inner)
    return annotation if annotation in (int, float) else str
