"""The estimator's inference as data: one frozen :class:`InferenceSettings` made of named stages.

An :class:`~nccflow.Estimator` runs a network on a pair in stages, each a frozen object of this module:

1. :class:`NetworkPasses` (``network``): the chains of network passes, from each start (zero flow, the pair's
   dominant translation), coarse to fine, to the final pass at the working size.
2. :class:`ClassicalCandidates` (``classical``): flows that need no network, each a :class:`Candidate` found by
   name in a registry (:func:`register_candidate`; OpenCV's DIS and the dominant homography of its flow in
   :mod:`nccflow.inference.classical`).
3. :class:`Choice` (``choice``): the per-pixel choice among the chains and the candidates by local census error
   (:mod:`nccflow.inference.choice`), with a colour weight and the margins by which a rival must beat a preferred
   candidate.
4. :class:`Fusion` (``fuse``): the per-pixel fusion of that answer with a single pass.
5. :class:`Refinement` (``refinement``): the variational refinement at the input resolution
   (:mod:`nccflow.inference.refinement`).

Each stage describes itself in the words of the model cards (:meth:`InferenceSettings.describe`), estimates its
memory (:meth:`InferenceSettings.memory`), records itself as plain data (:meth:`InferenceSettings.options`: the
keyword options of :class:`~nccflow.Estimator`, which results, checkpoints and the corpus digest store), and
declares its command-line flags (:meth:`InferenceSettings.flags`, shared by every command that infers). A new
classical candidate is one :class:`Candidate` subclass registered with :func:`register_candidate`; the options,
the flags, the records and the descriptions then know it.

Nothing here imports torch at import time, so that the command line's ``--help`` stays fast; the stages import
what they run when they run.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

from .candidates import CANDIDATES, Candidate, register_candidate

if TYPE_CHECKING:
    from torch import Tensor

    from ..models.fitting import Fit

__all__ = ["InferenceSettings", "NetworkPasses", "ClassicalCandidates", "Candidate", "Choice", "Fusion", "Refinement",
           "Offer", "Flag", "NetworkBudget", "CANDIDATES", "register_candidate", "candidates", "describe_settings",
           "STARTS", "PIPELINES", "OPTIONS", "REFINE_BYTES_PER_PIXEL"]

# Where a chain of network passes may start: zero flow, or the pair's dominant translation (phase correlation,
# :func:`nccflow.inference.estimator.dominant_translation`).
STARTS = ("zero", "global")
# Peak bytes per input pixel of the variational refinement (one pair at a time, host memory), measured by
# benchmarks/refine_memory.py: 220 B/px at 448x1024 down to 146 B/px at 3000x3000 (benchmarks/refine_memory.txt);
# the largest, rounded up.
REFINE_BYTES_PER_PIXEL = 230.0


@dataclass(frozen=True)
class Flag:
    """One command-line flag of an inference option (:meth:`InferenceSettings.flags`).

    Attributes:
        name: the flag (``--max-side``). option: the keyword option it sets (the argparse ``dest``).
        help: what it does. metavar: its value's name in the help. parse: ``text -> value`` (raising
        :class:`argparse.ArgumentTypeError` with one line), None for a boolean flag (``--x`` / ``--no-x``).
        choices: the values it takes, where they are fixed. recommended: whether its default is the model's
        recommendation (the command line then names the default model's).
    """

    name: str
    option: str
    help: str
    metavar: str | None = None
    parse: Callable[[str], object] | None = None
    choices: tuple[str, ...] | None = None
    recommended: bool = True


@dataclass(frozen=True)
class NetworkBudget:
    """What a stage's memory estimate needs to know of the network: its ``multiple``, the peak bytes per pixel
    of its input in one pass (``bytes_per_pixel``) and whether chains that share a route run as one batch
    (``batches_chains``)."""

    multiple: int
    bytes_per_pixel: float
    batches_chains: bool


@dataclass(frozen=True)
class Offer:
    """One candidate of the per-pixel choice for a batch of pairs.

    Attributes:
        name: the chain's start (``"zero"``, ``"global"``) or the candidate's name (``"dis"``).
        flow: (B, 2, H, W) float32 px at the input resolution.
        applies: None where it is a candidate on every pair, else a (B,) bool tensor of the pairs it is one on
            (elsewhere it is never chosen).
        rival: the name the choice's margins know it by: ``"chain"`` for every chain, else ``name``.
        preferred: kept at a pixel unless a rival beats it by the rival's margin (:class:`Choice`).
    """

    name: str
    flow: Tensor
    applies: Tensor | None = None
    rival: str = ""
    preferred: bool = False


# ---------------------------------------------------------------------------------------------- checks
def _flag(value, name: str) -> bool:
    """An on/off option as a bool; not ``bool(value)``, which would read ``"false"`` or ``"none"`` as on."""
    import numpy as np

    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _names(value) -> tuple | None:
    """A name or an iterable of names as a tuple; None for anything else (a dict, a number)."""
    if isinstance(value, str):
        return (value,)
    if hasattr(value, "__iter__") and not isinstance(value, (dict, bytes)):
        return tuple(value)
    return None


def _type_error(expected: str, text: str) -> argparse.ArgumentTypeError:
    return argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")


def _parse_side(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise _type_error("a positive integer", text) from None
    if value < 1:
        raise _type_error("a positive integer", text)
    return value


def _parse_side_or_none(text: str) -> int | None:
    return None if text.strip().lower() == "none" else _parse_side(text)


def _parse_sides(text: str) -> tuple[int, ...]:
    if text.strip().lower() == "none":
        return ()
    try:
        sides = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise _type_error("'none' or increasing sides in px separated by commas (e.g. 192)", text) from None
    if any(s < 1 for s in sides) or list(sides) != sorted(set(sides)):
        raise _type_error("'none' or increasing sides in px separated by commas (e.g. 192)", text)
    return sides


def _parse_starts(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names or any(n not in STARTS for n in names) or len(set(names)) < len(names):
        raise _type_error(f"distinct names from {', '.join(STARTS)} separated by commas", text)
    return tuple(s for s in STARTS if s in names)


def _parse_classical(text: str) -> tuple[str, ...]:
    registry = candidates()
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if names == ("none",):
        return ()
    if not names or any(n not in registry for n in names) or len(set(names)) < len(names):
        raise _type_error(f"'none' or distinct names from {', '.join(registry)} separated by commas", text)
    for name in names:
        for needed in registry[name].requires:
            if needed not in names:
                raise argparse.ArgumentTypeError(f"{name!r} {registry[name].requires_why}, so it needs {needed!r} too "
                                                 f"({','.join(n for n in registry if n in {*names, needed})}), "
                                                 f"got {text!r}")
    return names


def _parse_colour_weight(text: str) -> float:
    from .choice import MAX_COLOUR_WEIGHT, check_colour_weight

    try:
        return check_colour_weight(float(text))
    except ValueError:
        raise _type_error(f"a number from 0 to {MAX_COLOUR_WEIGHT:g}", text) from None


def _parse_margins(text: str) -> tuple[float, float]:
    from .choice import check_margins

    try:
        return check_margins([float(t) for t in text.split(",")], 3)
    except ValueError:
        raise _type_error("two numbers in [0, 1) as D,N (e.g. 0.4,0.15; 0,0 for the plain lowest cost)",
                          text) from None


# ---------------------------------------------------------------------------------------------- stages
@dataclass(frozen=True)
class NetworkPasses:
    """The chains of network passes (``network``).

    Every pass fits the pair to the network with :func:`nccflow.models.fitting.fit_to_network` and brings the
    flow back to the input's pixels. The final pass runs at the working size (``size``, else the input scaled so
    that its longer side is at most ``max_side``, then padded or resized to the network's multiple by ``mode``);
    with ``coarse_to_fine`` = (s1, s2, ...) it is preceded by passes at longer sides s1, s2, ... (those below the
    working size's longer side), each of which sees the second image warped by the flow so far and adds the
    residual it finds. One chain runs from each of ``starts`` (:data:`STARTS`); the ``"global"`` start's chain
    begins with one more pass at ``global_pass`` px when that is coarser than its first.
    """

    mode: str = "pad"
    size: tuple[int, int] | None = None
    max_side: int | None = None
    coarse_to_fine: tuple[int, ...] = ()
    starts: tuple[str, ...] = ("zero",)
    global_pass: int | None = None

    name: ClassVar[str] = "network"
    keys: ClassVar[tuple[str, ...]] = ("mode", "max_side", "size", "coarse_to_fine", "starts", "global_pass")
    flags: ClassVar[tuple[Flag, ...]] = (
        Flag("--max-side", "max_side", "run the final network pass at a longer side of at most this many px (the "
             "flow is returned at the input size)", "PX", _parse_side),
        Flag("--coarse-to-fine", "coarse_to_fine", "longer sides (px) of coarse passes before the final one, "
             "coarsest first, comma-separated, or 'none'", "SIDES", _parse_sides),
        Flag("--starts", "starts", "where the chains of passes start: zero and/or global (the pair's dominant "
             "translation), comma-separated", "NAMES", _parse_starts),
        Flag("--global-pass", "global_pass", "the longer side (px) of one more first pass of the global start's "
             "chain, or 'none'", "PX", _parse_side_or_none),
    )

    @classmethod
    def checked(cls, multiple: int, mode="pad", max_side=None, size=None, coarse_to_fine=(), starts=("zero",),
                global_pass=None) -> NetworkPasses:
        """The stage for a network of output stride ``multiple``, its options checked and normalised (sides as
        ints, sequences as tuples). Raises ValueError naming the option that is outside its domain."""
        from ..models.fitting import FIT_MODES, check_side, check_size

        if mode not in FIT_MODES:
            raise ValueError(f"mode must be one of {FIT_MODES}, got {mode!r}")
        if isinstance(coarse_to_fine, (str, bytes, dict)) or not hasattr(coarse_to_fine, "__iter__"):
            raise ValueError(f"coarse_to_fine must be a sequence of sides in px (() for one pass), got "
                             f"{coarse_to_fine!r}")
        sides = tuple(check_side(s, "each side of coarse_to_fine") for s in coarse_to_fine)
        if any(s < multiple for s in sides) or list(sides) != sorted(set(sides)):
            raise ValueError(f"coarse_to_fine must be increasing sides of at least {multiple} px, got {list(sides)}")
        chosen = _names(starts)
        if not chosen or any(x not in STARTS for x in chosen) or list(chosen) != [x for x in STARTS if x in chosen]:
            raise ValueError(f"starts must be a non-empty subset of {list(STARTS)} in that order, got {starts!r}")
        if global_pass is not None and check_side(global_pass, "global_pass") < multiple:
            raise ValueError(f"global_pass must be a side of at least {multiple} px or None, got {global_pass!r}")
        return cls(mode=mode, size=None if size is None else check_size(size),
                   max_side=None if max_side is None else check_side(max_side, "max_side"), coarse_to_fine=sides,
                   starts=tuple(str(s) for s in chosen), global_pass=None if global_pass is None else int(global_pass))

    def fit(self, h: int, w: int, multiple: int) -> Fit:
        """How the final pass fits an (h, w) input to a network of output stride ``multiple``."""
        from ..models.fitting import fit_to_network

        return fit_to_network(h, w, multiple, size=self.size, max_side=self.max_side, mode=self.mode)

    def passes(self, h: int, w: int, multiple: int) -> list[Fit]:
        """The fits of every pass of a chain for an (h, w) input, coarsest first, the final :meth:`fit` last."""
        from ..models.fitting import fit_to_network

        final = self.fit(h, w, multiple)
        longest = max(final.working_size)
        coarse = [fit_to_network(h, w, multiple, max_side=s, mode=self.mode)
                  for s in self.coarse_to_fine if s < longest]
        return [*coarse, final]

    def route(self, start: str, h: int, w: int, multiple: int) -> list[Fit]:
        """The fits of the chain from ``start``: :meth:`passes`, after the ``global_pass`` for the ``"global"``
        start when it is coarser than their first."""
        from ..models.fitting import fit_to_network

        passes = self.passes(h, w, multiple)
        if start == "global" and self.global_pass is not None and self.global_pass < max(passes[0].working_size):
            return [fit_to_network(h, w, multiple, max_side=self.global_pass, mode=self.mode), *passes]
        return passes

    def describe(self) -> str:
        """The chains in the model cards' words."""
        final = f"a longer side of at most {self.max_side} px" if self.max_side else "the input size"
        coarse = self.coarse_to_fine
        text = (f"coarse-to-fine passes at {', '.join(str(s) for s in coarse)} px, then at {final}" if coarse
                else f"one pass at {final}")
        if self.starts == ("zero", "global"):
            text += ", from zero and from the pair's dominant translation (phase correlation)"
        elif self.starts == ("global",):
            text += ", started from the pair's dominant translation (phase correlation)"
        first = coarse[0] if coarse else self.max_side  # the first pass's longer side, where it is known
        if self.global_pass and "global" in self.starts and (first is None or self.global_pass < first):
            text += f", the translation's chain from a first pass at {self.global_pass} px"
        return text

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """Peak bytes of the network passes for ``batch`` pairs of height x width: the largest pass's network
        input, once per start that shares its route when such starts run as one batch."""
        pixels = max(int(h) * int(w) for h, w in (f.network_size for f in self.passes(height, width, budget.multiple)))
        chains = 1
        if budget.batches_chains:
            routes = [self.route(start, height, width, budget.multiple) for start in self.starts]
            chains = max(routes.count(route) for route in routes)
        return budget.bytes_per_pixel * pixels * chains * batch

    def record(self) -> dict:
        """Its options as plain data: mode, max_side, size ([H, W] or None), coarse_to_fine and starts as lists,
        global_pass."""
        return {"mode": self.mode, "max_side": self.max_side, "size": list(self.size) if self.size else None,
                "coarse_to_fine": list(self.coarse_to_fine), "starts": list(self.starts),
                "global_pass": self.global_pass}


def candidates() -> dict[str, type[Candidate]]:
    """The registry, with the built-in candidates (:mod:`nccflow.inference.classical`) registered."""
    from . import classical  # noqa: F401  (registers DIS and the homography)

    return CANDIDATES


@dataclass(frozen=True)
class ClassicalCandidates:
    """The classical candidates of the per-pixel choice (``classical``), in the registry's order."""

    candidates: tuple[Candidate, ...] = ()

    name: ClassVar[str] = "classical"
    keys: ClassVar[tuple[str, ...]] = ("classical",)
    flags: ClassVar[tuple[Flag, ...]] = (
        Flag("--classical", "classical", "classical candidates of the per-pixel choice, comma-separated, or 'none' "
             "(built in: 'dis', OpenCV's DIS flow, for strong expansion such as a camera driving; 'homography', the "
             "dominant homography of DIS's flow, for flat and covered background; docs/real-motion.md)", "NAMES",
             _parse_classical),
    )

    @classmethod
    def checked(cls, classical=()) -> ClassicalCandidates:
        """The stage of the candidates named ``classical`` (a name or names of :func:`candidates`), in the
        registry's order whatever the order given. Raises ValueError for an unknown or repeated name, or a
        candidate without one it requires."""
        registry = candidates()
        names = _names(classical)
        if names is None or any(x not in registry for x in names) or len(set(names)) < len(names):
            raise ValueError(f"classical must name distinct candidates of {list(registry)} (() for none), got "
                             f"{classical!r}")
        for name in names:
            for needed in registry[name].requires:
                if needed not in names:
                    raise ValueError(f"classical: {name!r} {registry[name].requires_why}, so it needs {needed!r} "
                                     f"too, got {classical!r}")
        preferred = [n for n in names if registry[n].preferred]
        if len(preferred) > 1:
            raise ValueError(f"classical: at most one preferred candidate, got {preferred}")
        return cls(tuple(registry[n]() for n in registry if n in names))

    @property
    def names(self) -> tuple[str, ...]:
        """The candidates' names, in the registry's order."""
        return tuple(c.name for c in self.candidates)

    def offers(self, image1: Tensor, image2: Tensor) -> list[Offer]:
        """The candidates that can run on the pair's frame size, each its :class:`Offer`; one that applies to no
        pair of the batch is left out."""
        h, w = image1.shape[-2:]
        flows: dict[str, Tensor] = {}
        offers = []
        for candidate in self.candidates:
            if not candidate.applies(h, w) or any(r not in flows for r in candidate.requires):
                continue
            flow, applies = candidate.flow(image1, image2, flows)
            flows[candidate.name] = flow
            if applies is not None and bool(applies.all()):
                applies = None
            if applies is None or bool(applies.any()):
                offers.append(Offer(candidate.name, flow, applies, candidate.name, candidate.preferred))
        return offers

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """What its candidates estimate beyond the per-pixel allowance (:meth:`Candidate.memory`), bytes."""
        return sum(c.memory(height, width, batch) for c in self.candidates)

    def record(self) -> dict:
        """Its option as plain data: ``classical``, the list of the candidates' names."""
        return {"classical": list(self.names)}


@dataclass(frozen=True)
class Choice:
    """The per-pixel choice among the chains and the classical candidates (``choice``): the lowest local census
    error (:func:`nccflow.inference.choice.local_census_error`, plus ``colour_weight`` times the colour
    difference), judged at the final pass's working size; where a preferred candidate applies, it is kept at a
    pixel unless a rival costs less than (1 - the rival's margin) times its cost. ``margins`` gives the margins by
    the rival's name (``"chain"`` for every chain, a candidate's name; a candidate it does not name has its own
    ``margin``).
    """

    colour_weight: float = 0.0
    margins: tuple[tuple[str, float], ...] = (("dis", 0.0), ("chain", 0.0))

    name: ClassVar[str] = "choice"
    keys: ClassVar[tuple[str, ...]] = ("colour_weight", "homography_margins")
    flags: ClassVar[tuple[Flag, ...]] = (
        Flag("--colour-weight", "colour_weight", "weight of the colour difference beside census in the per-pixel "
             "choice, 0-1000 (0: census alone; docs/evidence.md)", "W", _parse_colour_weight),
        Flag("--homography-margins", "homography_margins", "keep the homography at a pixel unless DIS's cost there "
             "is below 1 - D times its own or a chain's below 1 - N times ('0,0': the plain lowest cost; "
             "experiments/homography_margins.txt)", "D,N", _parse_margins),
    )

    @classmethod
    def checked(cls, colour_weight=0.0, homography_margins=(0.0, 0.0)) -> Choice:
        """The stage with its colour weight and its margins (m_dis, m_chain) checked. Raises ValueError."""
        from .choice import check_colour_weight, check_margins

        dis, chain = check_margins(homography_margins, 3, "homography_margins",
                                   "(m_dis, m_chain), two numbers in [0, 1)")
        return cls(check_colour_weight(colour_weight), (("dis", dis), ("chain", chain)))

    def margin(self, rival: str) -> float:
        """The margin by which the rival named ``rival`` must beat a preferred candidate."""
        named = dict(self.margins)
        if rival in named:
            return named[rival]
        known = CANDIDATES.get(rival)
        return float(known.margin) if known is not None else 0.0

    def judge(self) -> str:
        """What judges the choice, in words."""
        text = "local census error"
        return text + (f" plus {self.colour_weight:g} x the colour difference" if self.colour_weight else "")

    def choose(self, image1: Tensor, image2: Tensor, offers: list[Offer], size: tuple[int, int] | None) -> Tensor:
        """The per-pixel choice among ``offers`` (the chains first) for (B, 3, H, W) pairs, judged at ``size``
        (None: the input size): (B, 2, H, W) float32 px; one offer is returned as it is."""
        from .choice import fuse_flows

        if len(offers) == 1:
            return offers[0].flow
        preferred = next((o for o in offers if o.preferred), None)
        margins = where = None
        if preferred is not None:
            rivals = [o for o in offers if o is not preferred]
            rival_margins = [self.margin(o.rival) for o in rivals]
            if any(rival_margins):
                offers, margins, where = [*rivals, preferred], rival_margins, preferred.applies
        return fuse_flows(image1, image2, [o.flow for o in offers], size=size, colour_weight=self.colour_weight,
                          margins=margins, preferred=where, applies=[o.applies for o in offers])

    def describe(self, settings: InferenceSettings) -> str:
        """The choice in the model cards' words (it follows the chains' description)."""
        starts, chosen = settings.network.starts, settings.classical.candidates
        if not chosen:
            return f", the two chosen per pixel by {self.judge()}" if len(starts) == 2 else ""
        words = ["the two chains" if len(starts) == 2 else "the chain", *(c.words for c in chosen)]
        text = f"; {', '.join(words[:-1])} and {words[-1]} chosen per pixel by {self.judge()}"
        preferred = next((c for c in chosen if c.preferred), None)
        if preferred is not None:
            named = dict(self.margins)
            rivals = [(self.margin(c.name), f"{c.called}'s") for c in chosen
                      if c is not preferred and (c.name in named or self.margin(c.name))]
            rivals.append((self.margin("chain"), "a chain's"))
            if any(m for m, _ in rivals):
                (m, whose), *rest = rivals
                text += (f", {preferred.called} kept at a pixel unless {whose} cost there is below {1 - m:g} times "
                         f"its own" + "".join(f" or {w} below {1 - r:g} times" for r, w in rest))
        return text

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """None beyond the per-pixel allowance: the costs of K candidates at the judging size are (K, B, 1, h, w)."""
        return 0.0

    def record(self) -> dict:
        """Its options as plain data: ``colour_weight`` and ``homography_margins`` = [m_dis, m_chain]."""
        return {"colour_weight": self.colour_weight,
                "homography_margins": [self.margin("dis"), self.margin("chain")]}


@dataclass(frozen=True)
class Fusion:
    """The per-pixel fusion of the choice with a single pass from zero at the working size (``fuse``), judged
    at the input resolution by the choice's judge; it changes nothing for one pass from zero."""

    on: bool = False

    name: ClassVar[str] = "fuse"
    keys: ClassVar[tuple[str, ...]] = ("fuse",)
    flags: ClassVar[tuple[Flag, ...]] = (
        Flag("--fuse", "fuse", "also run one pass from zero at the working size and keep per pixel whichever "
             "explains the pair better; no effect on a single pass from zero (docs/real-motion.md measures it)"),
    )

    def runs(self, network: NetworkPasses, passes: int) -> bool:
        """Whether it runs for chains of ``passes`` passes: on, and more than one pass from zero."""
        return self.on and (passes > 1 or network.starts != ("zero",))

    def describe(self, settings: InferenceSettings) -> str:
        """The fusion in the model cards' words ("" where it does not run)."""
        network = settings.network
        if self.on and (network.coarse_to_fine or network.starts != ("zero",)):
            return f"fused per pixel with a single pass by {settings.choice.judge()}"
        return ""

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """None beyond the network stage's: its single pass is no larger than the final pass."""
        return 0.0

    def record(self) -> dict:
        """Its option as plain data: ``fuse``."""
        return {"fuse": self.on}


@dataclass(frozen=True)
class Refinement:
    """The variational refinement of the flow at the input resolution (``refinement``;
    :func:`nccflow.inference.refinement.refine_flow` with ``config``, a
    :class:`~nccflow.inference.refinement.VariationalConfig`; None: its default)."""

    on: bool = False
    config: object = None

    name: ClassVar[str] = "refinement"
    keys: ClassVar[tuple[str, ...]] = ("refine", "refinement")
    flags: ClassVar[tuple[Flag, ...]] = (
        Flag("--refine", "refine", "refine the flow at the input resolution by variational refinement (OpenCV; "
             "sub-pixel detail; docs/real-motion.md, its cost in docs/performance.md)"),
    )

    def __post_init__(self) -> None:
        from .refinement import as_variational_config

        object.__setattr__(self, "config", as_variational_config(self.config))

    def run(self, image1: Tensor, image2: Tensor, flow: Tensor) -> Tensor:
        """The refined flow when on, else ``flow``; (B, 2, H, W) px."""
        from .refinement import refine_flow

        return refine_flow(image1, image2, flow, self.config) if self.on else flow

    def describe(self, settings: InferenceSettings) -> str:
        """The refinement in the model cards' words ("" when off)."""
        if not self.on:
            return ""
        return (f"refined at the input resolution by variational refinement (a {self.config.levels}-level "
                f"pyramid, OpenCV)")

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """One pair at a time (:data:`REFINE_BYTES_PER_PIXEL`, host memory), whatever the batch."""
        return REFINE_BYTES_PER_PIXEL * height * width if self.on else 0.0

    def record(self) -> dict:
        """Its options as plain data: ``refine`` and ``refinement``, the fields of its config as a dict."""
        return {"refine": self.on, "refinement": dataclasses.asdict(self.config)}


# ---------------------------------------------------------------------------------------------- the whole
_STAGES = (NetworkPasses, ClassicalCandidates, Choice, Fusion, Refinement)
# Every keyword option of the settings (what :meth:`InferenceSettings.options` records), stage by stage.
OPTIONS = tuple(k for stage in _STAGES for k in stage.keys)
# Named pipelines a loader may be asked for instead of a model's recommended settings: "network" is the network's
# plain single pass from zero at the model's working size (its mode, size and max_side kept).
PIPELINES = {"model": {},
             "network": {"coarse_to_fine": (), "starts": ("zero",), "global_pass": None, "classical": (),
                         "colour_weight": 0.0, "homography_margins": (0.0, 0.0), "fuse": False, "refine": False}}
_LOADER_FLAGS = (
    Flag("--pipeline", "pipeline", "what runs: 'model' (the model's recommended inference, default) or 'network' "
         "(its network's plain single pass from zero at the model's working size); the flags below change either",
         None, None, tuple(PIPELINES), recommended=False),
    Flag("--resolution", "resolution", "run the network at the checkpoint's training size where it has one "
         "(default 'train'; images resized, flow rescaled back, as UFlow evaluates) or at each pair's native size",
         None, None, ("train", "native"), recommended=False),
)


@dataclass(frozen=True)
class InferenceSettings:
    """What an :class:`~nccflow.Estimator` runs, as named stages (see the module docstring). Frozen; build one
    from the estimator's keyword options with :meth:`from_options` and change one with :meth:`replace`."""

    network: NetworkPasses = field(default_factory=NetworkPasses)
    classical: ClassicalCandidates = field(default_factory=ClassicalCandidates)
    choice: Choice = field(default_factory=Choice)
    fusion: Fusion = field(default_factory=Fusion)
    refinement: Refinement = field(default_factory=Refinement)

    @property
    def stages(self) -> tuple:
        """The stages in the order they run."""
        return self.network, self.classical, self.choice, self.fusion, self.refinement

    @classmethod
    def from_options(cls, multiple: int = 1, **options) -> InferenceSettings:
        """The settings of the keyword options of :class:`~nccflow.Estimator` (:data:`OPTIONS`; the others at
        their defaults) for a network of output stride ``multiple``: ``mode``, ``max_side``, ``size``,
        ``coarse_to_fine``, ``starts``, ``global_pass`` (:class:`NetworkPasses`), ``classical``
        (:class:`ClassicalCandidates`), ``colour_weight``, ``homography_margins`` = (m_dis, m_chain)
        (:class:`Choice`), ``fuse`` (:class:`Fusion`), ``refine``, ``refinement`` (:class:`Refinement`).

        Raises:
            ValueError: an option outside its domain, in one line that names it. TypeError: an unknown option,
            ``fuse`` or ``refine`` not a bool, ``refinement`` of another type.
        """
        from .refinement import as_variational_config

        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise TypeError(f"unknown inference option(s) {unknown}; the options are {list(OPTIONS)}")
        of = {stage: {k: options[k] for k in stage.keys if k in options} for stage in _STAGES}
        network = NetworkPasses.checked(multiple, **of[NetworkPasses])
        classical = ClassicalCandidates.checked(**of[ClassicalCandidates])
        choice = Choice.checked(**of[Choice])
        fusion = Fusion(_flag(options.get("fuse", False), "fuse"))
        refinement = Refinement(_flag(options.get("refine", False), "refine"),
                                as_variational_config(options.get("refinement")))
        return cls(network, classical, choice, fusion, refinement)

    def replace(self, multiple: int = 1, **options) -> InferenceSettings:
        """These settings with ``options`` changed (checked as :meth:`from_options` checks them)."""
        return type(self).from_options(multiple, **{**self.options(), **options})

    def options(self) -> dict:
        """The settings as plain data: the keyword options of :class:`~nccflow.Estimator`, as results,
        checkpoints and the corpus digest record them (lists for sequences, the refinement's fields as a dict)."""
        out: dict = {}
        for stage in self.stages:
            out.update(stage.record())
        return out

    def describe(self) -> str:
        """The settings in words, as the model cards state them."""
        parts = [self.network.describe() + self.choice.describe(self), self.fusion.describe(self),
                 self.refinement.describe(self)]
        return "; ".join(p for p in parts if p)

    def memory(self, height: int, width: int, batch: int, budget: NetworkBudget) -> float:
        """Estimated peak bytes of the stages for ``batch`` pairs of height x width (see
        :func:`nccflow.inference.infer.inference_memory`, which adds the pairs and their flows)."""
        return sum(stage.memory(height, width, batch, budget) for stage in self.stages)

    @staticmethod
    def flags() -> tuple[Flag, ...]:
        """The command-line flags of the inference options, stage by stage, after the loader's own
        (``--pipeline``, ``--resolution``): the one definition every command that infers uses."""
        return _LOADER_FLAGS + tuple(f for stage in _STAGES for f in stage.flags)


def describe_settings(settings: dict | Iterable) -> str:
    """Keyword options of :class:`~nccflow.Estimator` (a dict, possibly partial, as a shipped model's entry gives
    them) in words, as the model cards state them (:meth:`InferenceSettings.describe`)."""
    return InferenceSettings.from_options(**dict(settings)).describe()
