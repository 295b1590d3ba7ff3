"""The command line's option types and shared option groups: each parses one value and
rejects a bad one with a message naming what is wrong (argparse turns it into one
``error:`` line, exit 2)."""

from __future__ import annotations

import argparse
import math

from pixorjax.core import limits

EXIT_USAGE = 2
DEFAULT_ALPHA_RANGE = (0.0, 0.1)  # per-group opacity range of the default TF
RANDOM_ALPHA_MAX = 0.3  # default upper opacity bound of random TFs (--random-tf, demo)


class Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line: ``PROG: error: MESSAGE (see PROG -h)``;
    and checks of several options together (:meth:`add_check`) run once they are all
    parsed, before any work, their ValueError such a line."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.checks = []

    def add_check(self, check) -> None:
        """Run ``check(namespace)`` after this parser's options are parsed."""
        self.checks.append(check)

    def parse_known_args(self, args=None, namespace=None):
        namespace, rest = super().parse_known_args(args, namespace)
        for check in self.checks:
            try:
                check(namespace)
            except ValueError as err:
                self.error(" ".join(str(err).split()))
        return namespace, rest

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} -h')\n")


def _numbers(text: str, count: int, form: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
    return values


def view_arg(text: str) -> tuple[float, float]:
    az, el = _numbers(text, 2, "AZ,EL in degrees (e.g. 30,20)")
    if not -90.0 < el < 90.0:
        raise argparse.ArgumentTypeError(f"elevation must be in (-90, 90) degrees, got {text!r}")
    return az, el


def size_arg(text: str) -> tuple[int, int]:
    parts = text.split(",")
    try:
        wh = [int(p) for p in parts]
    except ValueError:
        wh = []
    if len(wh) == 1:
        wh = wh * 2
    if len(wh) != 2 or min(wh) < 1:
        raise argparse.ArgumentTypeError(
            f"expected W,H (or N for N,N) as positive integers, got {text!r}")
    _check(limits.image_rays, wh[0], wh[1], "")
    return wh[0], wh[1]


def _check(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with its ValueError as an argparse error."""
    try:
        return fn(*args, **kwargs)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).strip()) from None


def _int(text: str):
    """``text`` as an int, or as it is (for the check to name it)."""
    try:
        return int(text)
    except ValueError:
        return text


def int_in(lo: int, hi: int, why: str = ""):
    """An argparse type: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}]{why}, got "
                                             f"{text!r}")
        return v

    return parse


positive_int = int_in(1, limits.INT32_MAX)
seed_arg = int_in(0, limits.MAX_SEED, " (32-bit seeds)")
groups_arg = int_in(1, limits.MAX_GROUPS)


def seed_batch(text: str) -> int:
    v = int_in(1, 4096)(text)
    if v & (v - 1):
        raise argparse.ArgumentTypeError(f"must be a power of two, got {text!r}")
    return v


def side_arg(text: str, least: int = 1) -> int:
    """An image side N (N x N rays)."""
    n = int_in(least, limits.INT32_MAX, "" if least == 1 else " (SSIM's 7x7 window)")(text)
    _check(limits.image_rays, n, n, "")
    return n


def eval_side(text: str) -> int:
    return side_arg(text, limits.MIN_SSIM_SIDE)


def rgb_arg(text: str) -> tuple[float, float, float]:
    rgb = _numbers(text, 3, "R,G,B with each value in [0, 1]")
    if not all(0.0 <= c <= 1.0 for c in rgb):
        raise argparse.ArgumentTypeError(f"expected R,G,B with each value in [0, 1], got {text!r}")
    return rgb[0], rgb[1], rgb[2]


def _value_range(text: str) -> tuple[float, float]:
    lo, hi = _numbers(text, 2, "LO,HI as two finite numbers (e.g. 0,255)")
    if not lo < hi:
        raise argparse.ArgumentTypeError(f"LO must be below HI, got {text!r}")
    return lo, hi


def float_in(lo: float, hi: float, *, lo_open: bool, hi_open: bool, unit: str = ""):
    """An argparse type: a finite float in the interval (lo|[lo, hi)|hi]."""
    text_range = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{unit}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (
            v < hi if hi_open else v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be in {text_range}, got {text!r}")
        return v

    return parse


positive_float = float_in(0.0, math.inf, lo_open=True, hi_open=True)
_early_stop = float_in(0.0, 1.0, lo_open=False, hi_open=True)
alpha_max = float_in(0.0, 1.0, lo_open=True, hi_open=False)
unit_closed = float_in(0.0, 1.0, lo_open=False, hi_open=False)
_fov = float_in(0.0, 180.0, lo_open=True, hi_open=True, unit=" degrees")
_percentile = float_in(0.0, 50.0, lo_open=False, hi_open=True)


def add_value_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--value-range", type=_value_range, default=None, metavar="LO,HI",
                   help="file values mapped to [0, 1] (outside: clipped), instead of their "
                        "min and max: for fill values or outliers (not for scenes)")
    g.add_argument("--clip-percentile", type=_percentile, default=None, metavar="P",
                   help="map the P-th to the (100 - P)-th percentile to [0, 1] (not for "
                        "scenes)")


def add_camera_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--distance", type=positive_float, default=4.0, metavar="D",
                   help="camera distance from the box centre, world units (default 4; the "
                        "box's longest side spans [-1, 1])")
    p.add_argument("--fov", type=_fov, default=35.0, metavar="DEG",
                   help="vertical field of view in degrees (default 35)")
    p.add_argument("--ortho", action="store_true", help="orthographic (parallel) projection")
    p.add_argument("--step", type=positive_float, default=1.0, metavar="S",
                   help="sample spacing in voxel units (default 1)")
    p.add_argument("--early-stop", type=_early_stop, default=0.0, metavar="T",
                   help="stop a ray once its transmittance drops below T (default 0: exact)")
    p.add_argument("--groups", type=groups_arg, default=None, metavar="M",
                   help="number of colour groups of the default palette (default: the "
                        "volume's suggested palette, else 9 quantile groups)")



def _widths(text: str) -> tuple[int, ...]:
    try:
        w = tuple(int(p) for p in text.split(","))
    except ValueError:
        w = ()
    if not w or min(w) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, "
                                         f"got {text!r}")
    return w


def widths_arg(text: str) -> tuple[int, ...]:
    """PixOrNet's layer widths: from the embedding and positional features of a sample,
    their training bounded by memory (``limits.check_widths``)."""
    from pixorjax.nets.pixornet import ModelConfig

    mc = ModelConfig(1, 1)
    return _check(limits.check_widths, _widths(text), "", inputs=mc.embed + mc.pos_features)


def opnet_widths_arg(text: str) -> tuple[int, ...]:
    """OpNet's hidden widths, their training bounded by memory with the least input (one
    sample's alpha and a latent of one) and output (one group and the transmittance)."""
    return _check(limits.check_widths, _widths(text), "", inputs=2, outputs=2)


def refine_arg(text: str) -> int:
    """``--refine S``: at most ``limits.MAX_PATTERN_GROUPS`` (int8 ray patterns)."""
    return _check(limits.check_pattern_groups, 1, _int(text), "")


def cases_arg(text: str) -> int:
    """Test cases of a 4:1:1 split (``limits.check_cases``)."""
    return _check(limits.check_cases, _int(text), "")


def fit_views_arg(text: str) -> int:
    """``evaluate --fit-views V``: the fit's patterns (``FeatureSettings.fit_size``
    rays a view, at least one sample each) bounded by memory (``limits.check_views``)."""
    from pixorjax.methods.settings import FeatureSettings

    side = FeatureSettings().fit_size
    return _check(limits.check_views, _int(text), side * side, 1, "", least=True)


def tfs_arg(text: str) -> int:
    """``evaluate --tfs T``: the TFs and their exact images bounded by memory
    (``limits.check_tfs``) at the least image side; ``EvalConfig`` checks them at the
    image size."""
    return _check(limits.check_tfs, _int(text), limits.MIN_SSIM_SIDE ** 2, "", least=True)


def _items(text: str, what: str) -> list[str]:
    """The non-empty entries of a comma-separated list; an error for none."""
    items = [p for p in text.split(",") if p]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {what}, got "
                                         f"{text!r}")
    return items


def _distinct(values, text: str) -> None:
    twice = sorted({str(v) for i, v in enumerate(values) if v in values[:i]})
    if twice:
        raise argparse.ArgumentTypeError(f"{', '.join(twice)} given more than once in "
                                         f"{text!r}")


def ratio_arg(text: str) -> float:
    return float_in(0.0, 1.0, lo_open=True, hi_open=False)(text)


def ratios_arg(text: str) -> tuple[float, ...]:
    ratios = [ratio_arg(p) for p in _items(text, "ratios in (0, 1]")]
    _distinct(ratios, text)
    return tuple(ratios)


def methods_arg(text: str) -> tuple[str, ...]:
    from pixorjax.methods.base import check_names

    try:  # an empty list, unknown names, a name twice: the check of EvalConfig
        return check_names(m for m in text.split(",") if m)
    except ValueError as err:  # (argparse names the option: not "methods: " again)
        raise argparse.ArgumentTypeError(str(err).removeprefix("methods: ")) from None


def families_arg(text: str) -> tuple[str, ...]:
    from pixorjax.core.tf_families import TF_FAMILIES

    fams = _items(text, f"TF families ({', '.join(TF_FAMILIES)})")
    bad = [f for f in fams if f not in TF_FAMILIES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown TF families {bad}; known: "
                                         f"{', '.join(TF_FAMILIES)}")
    _distinct(fams, text)
    return tuple(fams)
