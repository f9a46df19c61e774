"""Scene specs: what the simulator renders (data/scenes/*.yaml), with defaults and checks."""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from ..errors import SlscanError
from .sensor import ENCODINGS
from .workpieces import WORKPIECES

# name: (default, description). Every key a scene may set; anything else is rejected.
SCENE_KEYS = {
    "workpiece": ("vessel", f"part to scan: one of {sorted(WORKPIECES)}"),
    "width": (640, "camera image width, px (the paper's camera: 3856)"),
    "height": (480, "camera image height, px (the paper's camera: 2764)"),
    "right_scale": (1.0, "the right camera's pixels per left-camera pixel along each axis, for the "
                         "same field of view (0.5: a right camera of a quarter the pixels)"),
    "poses": (4, "number of turntable poses"),
    "step_deg": (45.0, "turntable step between poses, degrees"),
    "start_deg": (0.0, "turntable angle of the first pose, degrees"),
    "board_views": (12, "number of checkerboard views for calibration (0: none)"),
    "board": ({"inner_corners": [9, 6], "square_mm": 18.0},
              "checkerboard: inner corners [cols, rows] and square size, mm"),
    "working_distance": (500.0, "mm from the baseline's midpoint to the turntable axis"),
    "baseline": (120.0, "mm between the camera centres"),
    "projector": ([854, 480], "projector width, height, px (the paper's DLP: 854 x 480)"),
    "patterns": ("paper", "the pattern set: paper (white, black, each axis's codes most significant "
                          "first, then their inverses; stripes of width / 2**bits projector px) or "
                          "opencv (OpenCV's GrayCodePattern: 1-px stripes, ceil(log2(size)) bits, "
                          "each code beside its inverse, white and black last; bits is not used)"),
    "bits": ([7, 7], "Gray-code bits [columns, rows] (or one number for both)"),
    "inverses": (True, "project every code pattern with its inverse"),
    "noise": (1.0, "sensor noise scale: 0 none, 1 a 10 ke- full well (shot) + 0.5 DN read noise"),
    "ambient": (0.05, "ambient light, as a fraction of the projector's full white"),
    "albedo": (0.7, "diffuse reflectance of the part, 0..1"),
    "specular": (0.0, "strength of a Blinn-Phong specular lobe (metal), 0 none"),
    "interreflection": (0.0, "light the part casts onto itself once (one bounce of its diffuse and "
                             "specular light): 1 as physics has it, 0 none"),
    "shininess": (40.0, "exponent of the specular lobe"),
    "projector_blur_px": (0.6, "Gaussian blur sigma of the projected image, projector px"),
    "projector_black": (0.01, "light a projector leaks in its black pixels, fraction of white"),
    "supersample": (2, "rays per pixel along x and y (anti-aliasing); 1 = pixel centre only"),
    "bit_depth": (8, "bits per PNG sample: 8 or 16"),
    "encoding": ("linear", "what the cameras write: linear (the sensor's levels) or srgb (through the "
                           "sRGB curve, as cameras with gamma on and many renderers write them)"),
    "seed": (0, "random seed (noise, board poses): same seed, same bytes"),
}

_RANGES = {
    "width": (16, 20000), "height": (16, 20000), "right_scale": (0.25, 4.0), "poses": (1, 360),
    "board_views": (0, 200),
    "working_distance": (200.0, 2000.0), "baseline": (10.0, 1000.0), "noise": (0.0, 100.0),
    "ambient": (0.0, 1.0), "albedo": (0.0, 1.0), "specular": (0.0, 10.0), "interreflection": (0.0, 4.0),
    "shininess": (1.0, 10000.0), "projector_blur_px": (0.0, 20.0),
    "projector_black": (0.0, 0.5), "supersample": (1, 8), "seed": (0, 2 ** 63 - 1),
}
PATTERN_SETS = ("paper", "opencv")
_INTS = {"width", "height", "poses", "board_views", "supersample", "bit_depth", "seed"}
_FLOATS = {"right_scale", "step_deg", "start_deg", "working_distance", "baseline", "noise", "ambient",
           "albedo", "specular", "interreflection", "shininess", "projector_blur_px", "projector_black"}


def default_scene() -> dict:
    """A scene spec holding every key at its default."""
    return {k: copy.deepcopy(v[0]) for k, v in SCENE_KEYS.items()}


def right_size(scene: dict) -> tuple:
    """(w, h) px of the right camera of a checked scene (``width`` x ``height`` times ``right_scale``)."""
    s = scene["right_scale"]
    return max(16, round(scene["width"] * s)), max(16, round(scene["height"] * s))


def check_scene(spec: dict, where: str = "scene") -> dict:
    """Fill defaults into ``spec`` and check every value.

    Returns
    -------
    scene : dict
        A new dict with every key of :data:`SCENE_KEYS`; ``bits`` normalised to
        ``[bits_x, bits_y]``.

    Raises
    ------
    SlscanError
        Naming the first unknown key or bad value, with what is allowed.
    """
    if spec is None:
        spec = {}
    if not isinstance(spec, dict):
        raise SlscanError(f"{where}: expected a mapping of scene keys, got {type(spec).__name__}")
    unknown = sorted(set(spec) - set(SCENE_KEYS))
    if unknown:
        raise SlscanError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                          f"known keys: {', '.join(SCENE_KEYS)}")
    scene = default_scene()
    scene.update(copy.deepcopy(spec))
    for key in _INTS:
        if isinstance(scene[key], bool) or not isinstance(scene[key], int):
            raise SlscanError(f"{where}: {key} must be an integer ({SCENE_KEYS[key][1]}), "
                              f"got {scene[key]!r}")
    for key in _FLOATS:
        if isinstance(scene[key], bool) or not isinstance(scene[key], (int, float)):
            raise SlscanError(f"{where}: {key} must be a number ({SCENE_KEYS[key][1]}), "
                              f"got {scene[key]!r}")
        scene[key] = float(scene[key])
    for key, (lo, hi) in _RANGES.items():
        if not lo <= scene[key] <= hi:
            raise SlscanError(f"{where}: {key} = {scene[key]!r} is outside [{lo}, {hi}] "
                              f"({SCENE_KEYS[key][1]})")
    if scene["workpiece"] not in WORKPIECES:
        raise SlscanError(f"{where}: workpiece {scene['workpiece']!r} is unknown; "
                          f"choose one of {sorted(WORKPIECES)}")
    if scene["bit_depth"] not in (8, 16):
        raise SlscanError(f"{where}: bit_depth must be 8 or 16, got {scene['bit_depth']!r}")
    if scene["patterns"] not in PATTERN_SETS:
        raise SlscanError(f"{where}: patterns must be one of {', '.join(PATTERN_SETS)}, "
                          f"got {scene['patterns']!r}")
    proj = scene["projector"]
    if (not isinstance(proj, list) or len(proj) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and 2 <= v <= 16384 for v in proj)):
        raise SlscanError(f"{where}: projector must be [width, height] in px, each 2..16384, got {proj!r}")
    if scene["encoding"] not in ENCODINGS:
        raise SlscanError(f"{where}: encoding must be one of {', '.join(ENCODINGS)}, "
                          f"got {scene['encoding']!r}")
    if not isinstance(scene["inverses"], bool):
        raise SlscanError(f"{where}: inverses must be true or false, got {scene['inverses']!r}")
    bits = scene["bits"]
    bits = [bits, bits] if isinstance(bits, int) and not isinstance(bits, bool) else bits
    if (not isinstance(bits, list) or len(bits) != 2
            or not all(isinstance(b, int) and not isinstance(b, bool) and 0 <= b <= 16 for b in bits)
            or bits[0] < 1):
        raise SlscanError(f"{where}: bits must be an integer or [bits_x, bits_y], each 0..16 "
                          f"and bits_x >= 1, got {scene['bits']!r}")
    scene["bits"] = bits
    board = scene["board"]
    if (not isinstance(board, dict) or set(board) != {"inner_corners", "square_mm"}
            or not isinstance(board["inner_corners"], list) or len(board["inner_corners"]) != 2
            or not all(isinstance(c, int) and c >= 2 for c in board["inner_corners"])
            or not isinstance(board["square_mm"], (int, float)) or board["square_mm"] <= 0):
        raise SlscanError(f"{where}: board must be {{inner_corners: [cols, rows] (each >= 2), "
                          f"square_mm: > 0}}, got {board!r}")
    board["square_mm"] = float(board["square_mm"])
    return scene


def load_scene(path) -> dict:
    """Read a scene spec YAML file and return it checked, with defaults filled in."""
    path = Path(path)
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise SlscanError(f"{path}: cannot read the scene spec: {e}") from None
    except yaml.YAMLError as e:
        raise SlscanError(f"{path}: not valid YAML: {e}") from None
    return check_scene(spec, str(path))
