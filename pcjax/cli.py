"""What every command line shares: one-line errors and option types checked by pcjax.limits.

Every command (train.py, evaluate.py, python -m convert, pcjax.data.build, pcjax.data.synthetic, the ablation,
the benchmarks) exits with one line on stderr when something is wrong, never a usage dump or a traceback
(docs/failures.md): a bad command line is exit status 2.
"""

import argparse
import os

from pcjax import limits


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, "error: MESSAGE (PROG --help lists the options)", exit 2."""

    def error(self, message):
        self.exit(2, f"error: {message} ({self.prog} --help lists the options)\n")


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
