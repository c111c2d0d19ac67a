"""Procedural object classes: a seeded generator of many shape classes sharing one canonical frame.

A class is a `Template`: a body (a vertical prism with a box, octagon or dodecagon section) and up to four
attachments, each picked from a short list (what stands under the body, what sits on top, what hangs on its left
and right sides, what sticks out at the back), with its proportions and colours. An instance is the template with
every proportion scaled by its own random factor (up to ±`INSTANCE_JITTER` in log scale) and its colours shifted.
Every part is a convex polyhedron placed against the body without interpenetrating it, so the painter's renderer of
pcjax.data.render draws the union exactly.

The canonical frame rule (docs/conventions.md, section 9), the same for every class:
- up (+z) points away from the ground the object stands on: the lowest part (legs, wheels, plinth, skids or the
  body itself) rests on the ground;
- front (−y, the side the camera sees at azimuth 0 and elevation 0) is the side carrying the face plate, a pale
  plate standing out of the body's front wall; every class has exactly one;
- the object is mirror-symmetric about its left-right plane x = 0, so left and right follow from up and front.

Classes whose renderings are nearly unchanged by a rotation (`SYMMETRY_ROTATIONS`) are rejected while generating,
measured by `symmetry_score`; `catalogue(seed, classes)` returns the kept classes with their scores.
"""

import contextlib
import dataclasses
import functools
import math
import os
from dataclasses import dataclass

import numpy as np

from pcjax.data import synthetic
from pcjax.data.render import Mesh, assemble, box, loft, prism, regular_polygon, render_mesh, with_mirror

SECTIONS = {"box": 4, "octagon": 8, "dodecagon": 12}  # body cross-section: sides of the regular polygon
BASES = ("none", "legs", "plinth", "wheels", "skids")
TOPS = ("none", "back", "roof", "block", "cap")
SIDES = ("none", "arms", "wings", "knobs")
REARS = ("none", "tail", "hump")
SOURCE = "procedural"
DEFAULT_SEED = 0
DEFAULT_CLASSES = 100
DEFAULT_IMAGES = 6000
DEFAULT_SIZE = 64  # rendered image side: the demo's crops are 32 px
NOVEL_FRACTION = 0.2  # as ObjectNet3D's 20 novel of 100 classes
INSTANCES = 12  # instances per class; the first TRAIN_INSTANCES train, the others validate (base classes)
TRAIN_INSTANCES = 9
INSTANCE_JITTER = 0.15  # an instance scales each proportion by exp(U(−0.15, 0.15))
COLOUR_JITTER = 18.0  # an instance shifts each colour channel by U(−18, 18)

# Symmetry check: renderings at pose R and at R·S, S one of these rotations of the object (degrees about an
# object axis); a class is kept when, for every S, the median over SYMMETRY_POSES random poses of the mean absolute
# pixel difference (0-255, black background, SYMMETRY_SIZE px) is at least MIN_SYMMETRY_SCORE.
SYMMETRY_ROTATIONS = (("z", 90.0), ("z", 180.0), ("z", 270.0), ("x", 180.0), ("y", 180.0))
SYMMETRY_POSES = 16
SYMMETRY_SIZE = 64
MIN_SYMMETRY_SCORE = (
    9.0  # by this measure the nearly 180°-symmetric hand-made car, table, house score 4.5-6.7 (docs/procedural.md)
)
_MAX_TRIES = 20  # candidate templates per kept class before giving up


@dataclass(frozen=True)
class Template:
    """One procedural class. kinds: section, base, top, sides, rear (one of SECTIONS, BASES, TOPS, SIDES, REARS);
    sizes: {name: object units or fraction} (see `_parts`); colours: {role: (r, g, b) 0-255}."""

    name: str
    key: tuple  # (generator seed, class index): seeds the instances
    section: str
    base: str
    top: str
    sides: str
    rear: str
    sizes: tuple  # ((name, value), ...) sorted by name
    colours: tuple  # ((role, (r, g, b)), ...)

    @property
    def structure(self) -> str:
        """The kinds of the parts, e.g. 'octagon body, legs below, back on top, arms, no rear'."""
        rear = "no rear" if self.rear == "none" else f"{self.rear} at the rear"
        return f"{self.section} body, {self.base} below, {self.top} on top, {self.sides} on the sides, {rear}"


def _hsv_colour(hue: float, saturation: float, value: float):
    """HSV in [0, 1] -> (r, g, b) floats 0-255."""
    h6 = (hue % 1.0) * 6.0
    k = np.array([5.0, 3.0, 1.0])
    rgb = value - value * saturation * np.clip(np.minimum((k + h6) % 6, 4 - (k + h6) % 6), 0, 1)
    return tuple(float(c) for c in 255.0 * rgb)


def _random_sizes(rng) -> dict:
    """Class-level proportions (object units unless named *_frac)."""
    return {
        "width": rng.uniform(0.6, 1.6),
        "depth": rng.uniform(0.6, 1.6),
        "height": rng.uniform(0.4, 1.4),
        "leg_height": rng.uniform(0.3, 0.9),
        "leg_frac": rng.uniform(0.08, 0.16),
        "plinth_height": rng.uniform(0.1, 0.35),
        "plinth_frac": rng.uniform(0.45, 0.8),
        "wheel_radius": rng.uniform(0.15, 0.3),
        "wheel_width": rng.uniform(0.08, 0.16),
        "skid_height": rng.uniform(0.08, 0.2),
        "back_height": rng.uniform(0.4, 1.0),
        "back_frac": rng.uniform(0.1, 0.25),
        "roof_height": rng.uniform(0.25, 0.7),
        "roof_frac": rng.uniform(0.1, 0.6),
        "block_height": rng.uniform(0.2, 0.5),
        "block_frac": rng.uniform(0.4, 0.7),
        "block_shift": rng.uniform(0.0, 0.3),
        "cap_height": rng.uniform(0.05, 0.12),
        "arm_length": rng.uniform(0.12, 0.3),
        "arm_frac": rng.uniform(0.25, 0.45),
        "wing_span": rng.uniform(0.4, 0.9),
        "wing_sweep": rng.uniform(-0.2, 0.3),
        "knob_size": rng.uniform(0.1, 0.2),
        "tail_length": rng.uniform(0.2, 0.5),
        "tail_frac": rng.uniform(0.2, 0.5),
        "plate_width_frac": rng.uniform(0.45, 0.85),
        "plate_height_frac": rng.uniform(0.3, 0.6),
        "plate_centre_frac": rng.uniform(0.4, 0.6),
        "plate_depth": rng.uniform(0.06, 0.12),
    }


def _random_template(rng, name: str, key: tuple) -> Template:
    hue = rng.uniform()
    colours = {
        "body": _hsv_colour(hue, rng.uniform(0.4, 0.9), rng.uniform(0.45, 0.85)),
        "support": _hsv_colour(hue + rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.5)),
        "accent": _hsv_colour(hue + rng.uniform(0.15, 0.85), rng.uniform(0.5, 1.0), rng.uniform(0.5, 1.0)),
        "plate": _hsv_colour(rng.uniform(), rng.uniform(0.0, 0.2), rng.uniform(0.9, 1.0)),
    }
    kinds = {
        "section": list(SECTIONS)[int(rng.integers(len(SECTIONS)))],
        "base": BASES[int(rng.integers(len(BASES)))],
        "top": TOPS[int(rng.integers(len(TOPS)))],
        "sides": SIDES[int(rng.integers(len(SIDES)))],
        "rear": REARS[int(rng.integers(len(REARS)))],
    }
    sizes = tuple(sorted((k, float(v)) for k, v in _random_sizes(rng).items()))
    return Template(name=name, key=key, **kinds, sizes=sizes, colours=tuple(colours.items()))


def instance_parameters(template: Template, instance: int):
    """(sizes dict, colours dict) of instance `instance` in [0, INSTANCES): the class's proportions each scaled by
    exp(U(−INSTANCE_JITTER, INSTANCE_JITTER)), colours shifted by U(−COLOUR_JITTER, COLOUR_JITTER) per channel."""
    if not 0 <= instance < INSTANCES:
        raise ValueError(f"instance must be in [0, {INSTANCES}), got {instance}")
    rng = np.random.default_rng([*template.key, instance, 7])
    sizes = {k: v * math.exp(rng.uniform(-INSTANCE_JITTER, INSTANCE_JITTER)) for k, v in template.sizes}
    for k in ("wing_sweep", "block_shift"):  # signed or zero-based: jitter additively
        sizes[k] = dict(template.sizes)[k] + rng.uniform(-0.05, 0.05)
    colours = {
        role: tuple(float(np.clip(c + rng.uniform(-COLOUR_JITTER, COLOUR_JITTER), 0, 255)) for c in rgb)
        for role, rgb in template.colours
    }
    return sizes, colours


def _section(sides: int, half_width: float, half_depth: float):
    """(sides, 2) polygon in (x, y) with flat faces at x = ±half_width and y = ±half_depth."""
    return regular_polygon(sides, 1.0 / math.cos(math.pi / sides)) * np.array([half_width, half_depth])


def _parts(template: Template, sizes: dict, colours: dict):
    """The instance's convex parts (object units, z up from the ground at 0, front wall at y = −depth/2)."""
    sides = SECTIONS[template.section]
    half_w, half_d, height = sizes["width"] / 2, sizes["depth"] / 2, sizes["height"]
    edge = math.tan(math.pi / sides)  # half length of an axis-facing wall, as a fraction of the half width/depth
    body_c, support_c, accent_c, plate_c = (colours[k] for k in ("body", "support", "accent", "plate"))
    parts = []

    wheel_radius = min(sizes["wheel_radius"], 0.5 * height, 0.45 * half_d)
    base = template.base
    bottom = {
        "none": 0.0,
        "legs": sizes["leg_height"],
        "plinth": sizes["plinth_height"],
        "wheels": wheel_radius,
        "skids": sizes["skid_height"],
    }[base]
    top = bottom + height
    section = _section(sides, half_w, half_d)
    parts.append(prism(section, "z", bottom, top, body_c))

    if base == "legs":
        leg = sizes["leg_frac"] * min(half_w, half_d)
        inset = 0.8 if sides == 4 else 0.5  # leg corners inside the section
        x, y = inset * half_w, inset * half_d
        for y0 in (-y - leg / 2, y - leg / 2):
            parts += with_mirror(box(x - leg / 2, x + leg / 2, y0, y0 + leg, 0.0, bottom, support_c))
    elif base == "plinth":
        parts.append(prism(section * sizes["plinth_frac"], "z", 0.0, bottom, support_c))
    elif base == "wheels":
        for y in (-0.55 * half_d, 0.55 * half_d):
            wheel = regular_polygon(8, wheel_radius, centre=(y, wheel_radius))
            parts += with_mirror(prism(wheel, "x", half_w, half_w + sizes["wheel_width"], support_c))
    elif base == "skids":
        runner = 0.12 * half_w
        parts += with_mirror(
            box(0.6 * half_w - runner, 0.6 * half_w + runner, -1.1 * half_d, 1.1 * half_d, 0.0, bottom, support_c)
        )

    if template.top == "back":
        thickness = sizes["back_frac"] * 2 * half_d
        width = 0.9 * edge * half_w if sides > 4 else half_w
        parts.append(box(-width, width, half_d - thickness, half_d, top, top + sizes["back_height"], accent_c))
    elif template.top == "roof":
        parts.append(loft(section, section * sizes["roof_frac"], "z", top, top + sizes["roof_height"], accent_c))
    elif template.top == "block":
        shift = sizes["block_shift"] * half_d
        block = section * sizes["block_frac"] + np.array([0.0, shift])
        parts.append(prism(block, "z", top, top + sizes["block_height"], accent_c))
    elif template.top == "cap":
        parts.append(prism(section * 1.15, "z", top, top + sizes["cap_height"], accent_c))

    low_side = 2.0 * wheel_radius if base == "wheels" else bottom  # side parts clear the wheels
    span_y = 0.8 * edge * half_d
    if template.sides == "arms":
        z0 = max(bottom + 0.45 * height, low_side)
        z1 = max(z0 + sizes["arm_frac"] * height, z0 + 0.05)
        parts += with_mirror(box(half_w, half_w + sizes["arm_length"], -span_y, span_y, z0, z1, accent_c))
    elif template.sides == "wings":
        z = max(bottom + 0.55 * height, low_side + 0.03)
        tip, sweep = half_w + sizes["wing_span"], sizes["wing_sweep"]
        outline = [(half_w, -span_y), (tip, -0.35 * span_y + sweep), (tip, 0.35 * span_y + sweep), (half_w, span_y)]
        parts += with_mirror(prism(outline, "z", z - 0.03, z + 0.03, accent_c))
    elif template.sides == "knobs":
        s = min(sizes["knob_size"], span_y, 0.4 * height)
        z = max(bottom + 0.7 * height - s / 2, low_side)
        parts += with_mirror(box(half_w, half_w + s, -s / 2, s / 2, z, z + s, accent_c))

    span_x = 0.8 * edge * half_w
    if template.rear == "tail":
        width = sizes["tail_frac"] * span_x
        z0 = bottom + 0.6 * height
        parts.append(box(-width, width, half_d, half_d + sizes["tail_length"], z0, top, accent_c))
    elif template.rear == "hump":
        parts.append(
            box(-span_x, span_x, half_d, half_d + 0.5 * sizes["tail_length"], bottom, bottom + 0.4 * height, support_c)
        )

    plate_w = sizes["plate_width_frac"] * 0.95 * edge * half_w
    plate_h = sizes["plate_height_frac"] * height
    centre = bottom + sizes["plate_centre_frac"] * height
    z0, z1 = max(centre - plate_h / 2, bottom), min(centre + plate_h / 2, top)
    parts.append(box(-plate_w, plate_w, -half_d - sizes["plate_depth"], -half_d, z0, z1, plate_c))
    return parts


def instance_mesh(template: Template, instance: int) -> Mesh:
    """The normalised, renderable mesh of one instance (see pcjax.data.render.assemble)."""
    return _instance_mesh(template, instance)


@functools.lru_cache(maxsize=4096)
def _instance_mesh(template: Template, instance: int) -> Mesh:
    sizes, colours = instance_parameters(template, instance)
    return assemble(_parts(template, sizes, colours), symmetric=True, name=f"{template.name} instance {instance}")


def _axis_rotation(axis: str, degrees: float):
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def euler_from_matrix(rotation):
    """(3, 3) rotation -> (3,) degrees (azimuth in [0, 360), elevation in [−90, 90], in-plane in [−180, 180)) with
    R = Rz(i)·Rx(e − 90°)·Rz(−a) (docs/conventions.md, section 2); inverse of pcjax.euler_to_matrix away from
    e = ±90° (where a and i are not separable: a = 0 is returned)."""
    r = np.asarray(rotation, dtype=np.float64)
    sin_t = -math.hypot(r[2, 0], r[2, 1])  # t = e − 90° ∈ [−180°, 0°]
    tilt = math.atan2(sin_t, r[2, 2])
    if abs(sin_t) < 1e-12:
        azimuth, inplane = 0.0, math.atan2(r[1, 0], r[0, 0]) if r[2, 2] > 0 else math.atan2(-r[1, 0], -r[0, 0])
    else:
        azimuth = math.atan2(-r[2, 0] / sin_t, r[2, 1] / sin_t)
        inplane = math.atan2(r[0, 2] / sin_t, -r[1, 2] / sin_t)
    degrees = np.degrees([azimuth, tilt, inplane]) + np.array([0.0, 90.0, 0.0])
    degrees[0] %= 360.0
    degrees[2] = (degrees[2] + 180.0) % 360.0 - 180.0
    return degrees


def _rotation_matrix(angles_deg):
    """numpy twin of pcjax.euler_to_matrix for one pose."""
    a, e, i = np.radians(np.asarray(angles_deg, dtype=np.float64))
    return (
        _axis_rotation("z", math.degrees(i))
        @ _axis_rotation("x", math.degrees(e) - 90.0)
        @ _axis_rotation("z", -math.degrees(a))
    )


def symmetry_score(shape_mesh: Mesh, *, seed: int = 0, poses: int = SYMMETRY_POSES, size: int = SYMMETRY_SIZE):
    """{"z90": score, ...}: for each rotation S of SYMMETRY_ROTATIONS, the median over `poses` random poses of
    the mean absolute pixel difference (0-255, black background, `size` px) between the renderings at pose R and
    at R·S. An object symmetric under S scores 0 for it; the class's score is the minimum."""
    rng = np.random.default_rng([seed, 11])
    scores = {}
    angles = np.stack([rng.uniform(0, 360, poses), rng.uniform(-30, 65, poses), rng.uniform(-30, 30, poses)], 1)
    base = [render_mesh(shape_mesh, p, size=size, scale=0.9)[0].astype(np.int16) for p in angles]
    for axis, degrees in SYMMETRY_ROTATIONS:
        turn = _axis_rotation(axis, degrees)
        diffs = []
        for pose, image in zip(angles, base, strict=True):
            turned = euler_from_matrix(_rotation_matrix(pose) @ turn)
            other = render_mesh(shape_mesh, turned, size=size, scale=0.9)[0].astype(np.int16)
            diffs.append(float(np.abs(image - other).mean()))
        scores[f"{axis}{int(degrees)}"] = float(np.median(diffs))
    return scores


@dataclass(frozen=True)
class ProceduralClass:
    """A kept class: its template and its symmetry scores (`symmetry_score` of instance 0)."""

    template: Template
    symmetry: tuple  # ((rotation, score), ...)

    @property
    def name(self) -> str:
        return self.template.name

    @property
    def min_symmetry(self) -> float:
        return min(score for _, score in self.symmetry)


def class_names(classes: int):
    """Names of `classes` procedural classes: the first classes − novel_count(classes) base ('b000', …), the rest
    novel ('n000', …)."""
    base = classes - novel_count(classes)
    return tuple(f"b{k:03d}" for k in range(base)) + tuple(f"n{k:03d}" for k in range(classes - base))


def novel_count(classes: int) -> int:
    """Novel classes among `classes`: NOVEL_FRACTION of them, at least one when there are two or more."""
    return min(max(round(NOVEL_FRACTION * classes), 1), classes - 1) if classes > 1 else 0


def is_novel(name: str) -> bool:
    """True for a novel class name ('n…')."""
    return name.startswith("n")


def _score(template: Template, index: int) -> dict:
    """Symmetry scores of a candidate template's instance 0 (a worker's task)."""
    return symmetry_score(instance_mesh(template, 0), seed=index)


@contextlib.contextmanager
def _pool(workers: int):
    """A pool of `workers` spawned processes for the whole of a call, or None for one process (the spawning costs
    about a second a process: once, not once per batch)."""
    if workers <= 1:
        yield None
        return
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield pool


def _map(pool, function, tasks) -> list:
    """[function(*task)] in order, in `pool` when there is one."""
    if pool is None or len(tasks) <= 1:
        return [function(*task) for task in tasks]
    return pool.starmap(function, tasks)


def default_workers() -> int:
    """Processes for generating and rendering: the CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@functools.cache
def generate(seed: int = DEFAULT_SEED, classes: int = DEFAULT_CLASSES, workers: int = 1):
    """`classes` procedural classes of seed `seed` -> (tuple of ProceduralClass named by `class_names`, number of
    rejected candidate templates).

    Candidates are drawn one after the other; candidate j is kept when its structure (the five kinds) repeats no
    kept class's and its symmetry score (the minimum over SYMMETRY_ROTATIONS) is at least MIN_SYMMETRY_SCORE, until
    `classes` are kept. Candidates are scored `workers` at a time in worker processes: the result does not depend on
    `workers`."""
    if classes < 1:
        raise ValueError(f"classes must be >= 1, got {classes}")
    combos = len(SECTIONS) * len(BASES) * len(TOPS) * len(SIDES) * len(REARS)
    if classes > combos:
        raise ValueError(f"classes must be <= {combos} (distinct part structures), got {classes}")
    names = class_names(classes)
    rng = np.random.default_rng([seed, 5])
    kept, seen, drawn = [], set(), 0
    batch = max(1, 4 * workers)
    with _pool(workers) as pool:
        while len(kept) < classes:
            if drawn > _MAX_TRIES * classes:
                raise RuntimeError(f"only {len(kept)} acceptable templates in {drawn} candidates (seed {seed})")
            candidates = []
            for _ in range(batch):
                candidates.append(_random_template(rng, f"candidate{drawn}", (seed, drawn)))
                drawn += 1
            fresh = [t for t in candidates if _structure(t) not in seen]
            scores = dict(zip(fresh, _map(pool, _score, [(t, t.key[1]) for t in fresh]), strict=True))
            for template in candidates:
                if len(kept) == classes or _structure(template) in seen or template not in scores:
                    continue
                if min(scores[template].values()) < MIN_SYMMETRY_SCORE:
                    continue
                seen.add(_structure(template))
                named = dataclasses.replace(template, name=names[len(kept)])
                kept.append(ProceduralClass(named, tuple(scores[template].items())))
    used = max(k.template.key[1] for k in kept) + 1  # candidates drawn up to the last kept one
    return tuple(kept), used - classes


def _structure(template: Template) -> tuple:
    return template.section, template.base, template.top, template.sides, template.rear


def draw_scene_class(names: tuple, rng):
    """(class name, instance) uniformly over `names` and INSTANCES."""
    return names[int(rng.integers(len(names)))], int(rng.integers(INSTANCES))


def mesh_of(kept: tuple, name: str, instance: int) -> Mesh:
    """The mesh of instance `instance` of the class named `name` in `kept`."""
    for cls in kept:
        if cls.name == name:
            return instance_mesh(cls.template, instance)
    raise ValueError(f"no procedural class named {name!r}")


def scene_source(kept) -> synthetic.SceneSource:
    """The scenes of a procedural dataset of the classes `kept`: a class uniformly, an instance uniformly."""
    names = tuple(cls.name for cls in kept)
    return synthetic.SceneSource(SOURCE, functools.partial(draw_scene_class, names), functools.partial(mesh_of, kept))


def split_of(class_name: str, instance: int) -> str:
    """The split rule: every image of a novel class is val; a base class's instances below TRAIN_INSTANCES train,
    the others (instances training never sees) are val."""
    return "val" if is_novel(class_name) or instance >= TRAIN_INSTANCES else "train"


def build_dataset(
    out_dir,
    *,
    images: int = DEFAULT_IMAGES,
    seed: int = DEFAULT_SEED,
    classes: int = DEFAULT_CLASSES,
    size: int = 128,
    overwrite=False,
    progress=None,
    workers: int = 1,
):
    """Render `images` images of `classes` procedural classes of seed `seed` into out_dir (annotations.csv in the
    table format, source 'procedural', cad_index = instance + 1; split by `split_of`) -> the table's path.
    Image k depends only on (seed, classes, k), whatever `workers` generate and render. See
    pcjax.data.synthetic.write_dataset."""
    synthetic.check_build_arguments(images, size)
    kept, _ = generate(seed, classes, workers)
    return synthetic.write_dataset(
        out_dir,
        images=images,
        seed=seed,
        size=size,
        source=scene_source(kept),
        split=lambda index, scene: split_of(scene["shape"], scene["variant"]),
        overwrite=overwrite,
        progress=progress,
        workers=workers,
    )


def build_default(out_dir, *, images: int = DEFAULT_IMAGES, progress=None):
    """The built-in procedural benchmark as train.py renders it (DEFAULT_SEED, DEFAULT_CLASSES classes, DEFAULT_SIZE
    px, in default_workers() processes) -> table path."""
    return build_dataset(out_dir, images=images, size=DEFAULT_SIZE, progress=progress, workers=default_workers())
