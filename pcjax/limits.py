"""Range checks for every number that crosses into pcjax: command-line options, table cells, weights metadata,
detection boxes. One rule per kind of number, here, so that every reader refuses the same values the same way.

Arrays are float32 on the way into the model, so a number that is finite only as a Python float (1e39) is out
of range too: `finite_float32`. Errors are ValueError with a one-line message, "WHAT must be …, got VALUE", and
the caller's WHAT names the option, file, row or key (docs/failures.md).
"""

import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)
DEFAULT_IMAGE_SIZE = 224  # the paper's crop side, for weights that do not record theirs
MIN_IMAGE_SIZE = 32  # ResNet's five stride-2 stages leave a 1x1 map here; smaller crops carry no more information
MAX_BOX_AREA_RATIO = 4.0  # a box more than this many times its image's area is refused (no detector means one)


def finite_float32(values):
    """Mask (same shape) of the values that are finite and stay finite as float32 (|x| <= 3.4e38)."""
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(values) & (np.abs(values) <= FLOAT32_MAX)


def check_number(value, what: str, *, low=None, high=None, above=None, integer: bool = False):
    """`value` if it is a number finite in float32 (`finite_float32`), an integer when `integer`, >= low,
    > above and <= high (each bound when given); else ValueError "WHAT must be …, got VALUE"."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{what} must be a number, got {value!r}")
    try:
        finite = bool(finite_float32(value))
    except OverflowError:  # an int beyond float64
        finite = False
    if not finite:
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    if integer and not float(value).is_integer():
        raise ValueError(f"{what} must be an integer, got {value!r}")
    for bound, fails, words in ((low, lambda b: value < b, ">="), (above, lambda b: value <= b, ">"),
                                (high, lambda b: value > b, "<=")):  # fmt: skip
        if bound is not None and fails(bound):
            raise ValueError(f"{what} must be {words} {bound}, got {value!r}")
    return value


def image_size(value, what: str) -> int:
    """A crop side in pixels: an integer >= MIN_IMAGE_SIZE (and below 2**16). ValueError naming `what`."""
    return int(check_number(value, what, low=MIN_IMAGE_SIZE, high=65535, integer=True))


def check_box(box, image_hw, what: str, *, max_area_ratio: float = MAX_BOX_AREA_RATIO):
    """(left, upper, right, lower) pixels of an image (height, width) -> the box clipped to the image, (4,)
    float64. ValueError naming `what` when the box is not finite in float32, empty, outside the image, or
    more than `max_area_ratio` times the image's area (nothing to crop there but black, and memory)."""
    box = np.asarray(box, np.float64).reshape(4)
    height, width = (int(v) for v in image_hw[:2])
    left, upper, right, lower = box.tolist()
    shown = [float(v) for v in box]
    if not finite_float32(box).all():
        raise ValueError(f"{what}: box {shown} is not finite")
    if right <= left or lower <= upper:
        raise ValueError(f"{what}: box {shown} is empty (right <= left or lower <= upper)")
    if right <= 0 or lower <= 0 or left >= width or upper >= height:
        raise ValueError(f"{what}: box {shown} lies outside the {width}x{height} image")
    check_box_area(box, image_hw, what, max_area_ratio=max_area_ratio)
    return clip_box(box, image_hw)


def check_box_area(box, image_hw, what: str, *, max_area_ratio: float = MAX_BOX_AREA_RATIO) -> None:
    """ValueError naming `what` when a (left, upper, right, lower) box is more than `max_area_ratio` times the
    area of its image (height, width)."""
    left, upper, right, lower = (float(v) for v in np.asarray(box, np.float64).reshape(4))
    height, width = (int(v) for v in image_hw[:2])
    if (right - left) * (lower - upper) > max_area_ratio * width * height:
        shown = [left, upper, right, lower]
        raise ValueError(
            f"{what}: box {shown} is more than {max_area_ratio:g} times the area of the {width}x{height} image"
        )


def clip_box(box, image_hw):
    """(left, upper, right, lower) -> the part inside an image (height, width), (4,) float64 (what is cropped:
    outside the image there is only black, and a huge box would allocate it all)."""
    left, upper, right, lower = (float(v) for v in np.asarray(box, np.float64).reshape(4))
    height, width = (float(v) for v in image_hw[:2])
    return np.array([max(left, 0.0), max(upper, 0.0), min(right, width), min(lower, height)])
