"""pcjax-convert SRC DST [--arch ARCH] [--verify]   (from a clone also: python -m convert, python -m pcjax.convert)

A torch checkpoint SRC (MoCo v1/v2, PoseContrast's re-saved MoCo, torchvision, PoseContrast ckpt.pth) becomes a
pcjax safetensors weights file DST; a pcjax weights file SRC becomes a torch checkpoint DST (net_feat/net_vp
when it has a head, else a torchvision-style ResNet state_dict). The direction is read off SRC's content.
Exit status: 0 done, 1 --verify found a difference above tolerance, 2 the input could not be converted (or
verified: PCJAX_ONEDNN=1 where oneDNN cannot be built), or DST is SRC.
"""

import os
import sys
import time

from pcjax.cli import OneLineParser, check_outputs_apart, int_at_least
from pcjax.model import BACKBONES

VERIFY_TOLERANCE = 1e-4


def _parser():
    parser = OneLineParser(prog="pcjax-convert", description=__doc__.split("\n\n")[1])
    parser.add_argument("src", help="torch checkpoint (.pth/.pth.tar) or pcjax weights file (.safetensors)")
    parser.add_argument("dst", help="output: .safetensors for a torch SRC, a torch file for a safetensors SRC")
    parser.add_argument(
        "--arch",
        choices=tuple(BACKBONES),
        default=None,
        help="expected architecture (default: inferred from the keys; a mismatch is an error)",
    )
    parser.add_argument(
        "--verify",
        action="store_true",
        help="run torch and pcjax on a random batch (eval mode) and print the max relative difference",
    )
    parser.add_argument(
        "--verify-batch", type=int_at_least(1), default=2, help="images in the --verify batch (default 2)"
    )
    parser.add_argument(
        "--verify-size", type=int_at_least(32), default=224, help="image side for --verify (default 224)"
    )
    return parser


def _print_counts(params, state):
    from pcjax.convert.core import count_tensors

    trained, buffers, scalars = count_tensors(params, state)
    print(f"tensors: {trained + buffers} ({trained} trained, {buffers} batch-norm state); parameters: {scalars:,}")


def _to_weights(args, start):
    from pcjax.convert.core import FORMAT_DESCRIPTIONS, convert_to_safetensors, summarize_dropped

    conversion = convert_to_safetensors(args.src, args.dst, args.arch)
    seconds = time.perf_counter() - start
    print(f"format: {conversion.format} ({FORMAT_DESCRIPTIONS[conversion.format]})")
    if conversion.dropped:
        print(f"dropped: {summarize_dropped(conversion.dropped)}")
    for note in conversion.notes:
        print(f"note: {note}")
    how = "inferred from the keys" if conversion.arch_inferred else "as requested, matches the keys"
    print(f"architecture: {conversion.arch} ({how}); head: {'yes' if 'head' in conversion.params else 'no'}")
    _print_counts(conversion.params, conversion.state)
    print(f"wrote {args.dst} ({os.path.getsize(args.dst) / 1e6:.1f} MB) in {seconds:.2f} s")
    return conversion.params, conversion.state, conversion.torch


def _to_torch(args, start):
    from pcjax.convert.core import read_weights, torch_checkpoint_object, torch_state_dicts
    from pcjax.convert.errors import ArchitectureError
    from pcjax.convert.torch_files import write_torch_file

    params, state = read_weights(args.src)
    arch, parts = torch_state_dicts(params, state, args.src)
    if args.arch is not None and args.arch != arch:
        raise ArchitectureError(f"{args.src}: holds a {arch}, not the requested {args.arch}")
    write_torch_file(args.dst, torch_checkpoint_object(parts))
    seconds = time.perf_counter() - start
    layout = "{net_feat, net_vp} (PoseContrast)" if "head" in parts else "ResNet state_dict (torchvision names)"
    print(f"format: pcjax weights -> torch {layout}, no fc")
    print(f"architecture: {arch}; head: {'yes' if 'head' in parts else 'no'}")
    _print_counts(params, state)
    print(f"wrote {args.dst} ({os.path.getsize(args.dst) / 1e6:.1f} MB) in {seconds:.2f} s")
    return params, state, parts


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    from pcjax.convert.core import is_safetensors
    from pcjax.convert.errors import ConversionError

    start = time.perf_counter()
    reverse = is_safetensors(args.src)
    if not reverse and args.src.endswith(".safetensors"):
        found = os.path.isfile(args.src)
        parser.error(f"{args.src}: {'not a readable safetensors file (no valid header)' if found else 'no such file'}")
    if reverse and args.dst.endswith(".safetensors"):
        parser.error(f"{args.src} is a safetensors file, so DST must be a torch file name (.pth)")
    if not reverse and not args.dst.endswith(".safetensors"):
        parser.error(f"{args.src} is read as a torch checkpoint, so DST must be a .safetensors file name")
    try:
        check_outputs_apart([("DST", args.dst)], [("SRC", args.src)])
    except ValueError as err:
        parser.error(str(err))
    try:
        params, state, torch_parts = (_to_torch if reverse else _to_weights)(args, start)
    except ConversionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # e.g. DST's folder is not writable
        print(f"error: {err.filename or args.dst}: {err.strerror or err}", file=sys.stderr)
        return 2
    if not args.verify:
        return 0
    from pcjax.convert.verify import compare
    from pcjax.onednn import OneDNNUnavailable

    try:
        diffs = compare(params, state, torch_parts, batch=args.verify_batch, size=args.verify_size)
    except (OneDNNUnavailable, ValueError) as err:  # ValueError: a PCJAX_ONEDNN value that is not a mode
        print(f"error: --verify: {err} (wrote {args.dst}; verify again with PCJAX_ONEDNN=auto)", file=sys.stderr)
        return 2
    shown = ", ".join(f"{name} {value:.2e}" for name, value in diffs.items())
    ok = max(diffs.values()) <= VERIFY_TOLERANCE
    print(
        f"verify ({args.verify_batch} random {args.verify_size}x{args.verify_size} images, eval mode): max relative "
        f"difference torch vs pcjax: {shown} -> {'ok' if ok else 'FAILED'} (tolerance {VERIFY_TOLERANCE:g})"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
