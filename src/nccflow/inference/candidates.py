"""Classical candidates of the estimator's per-pixel choice as stages: the :class:`Candidate` base class and the
registry by name (:data:`CANDIDATES`, :func:`register_candidate`).

A new candidate is one subclass in one file: its name, its words, where it applies and its :meth:`Candidate.flow`,
registered with :func:`register_candidate`. The estimator's option ``classical``, the ``--classical`` flag, the
recorded settings and :func:`nccflow.inference.settings.describe_settings` then know it; the built-in ones are
:mod:`nccflow.inference.classical`'s. Nothing here imports torch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:
    from torch import Tensor

__all__ = ["Candidate", "CANDIDATES", "register_candidate"]


class Candidate(ABC):
    """A classical candidate of the per-pixel choice: a flow that needs no network.

    A subclass sets the class attributes and defines :meth:`flow`, and is registered by name with
    :func:`register_candidate`; ``Estimator(classical=[..., name])``, ``--classical``, the recorded settings and
    :func:`~nccflow.inference.settings.describe_settings` then know it.

    Attributes:
        name: what ``classical`` calls it. words: what it is, in the model cards' words (``"OpenCV's DIS flow at
            the input size"``). called: its short name in a sentence (``"DIS"``).
        requires: names of the candidates whose flows it is computed from (listed, and computed, before it).
        requires_why: why, in words, for the message that refuses it alone.
        preferred: kept at a pixel unless a rival beats it by the rival's margin (at most one such candidate).
        margin: its margin as a rival of a preferred candidate, where the choice's ``margins`` do not name it.
    """

    name: ClassVar[str] = ""
    words: ClassVar[str] = ""
    called: ClassVar[str] = ""
    requires: ClassVar[tuple[str, ...]] = ()
    requires_why: ClassVar[str] = "is computed from their flows"
    preferred: ClassVar[bool] = False
    margin: ClassVar[float] = 0.0

    def applies(self, h: int, w: int) -> bool:
        """Whether it can run on an (h, w) frame at all; the choice leaves it out where it cannot."""
        return True

    @abstractmethod
    def flow(self, image1: Tensor, image2: Tensor, earlier: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Its flow for (B, 3, H, W) RGB pairs in [0, 1], given the flows of the candidates computed before it
        (``earlier``, by name: those it ``requires`` among them).

        Returns:
            (B, 2, H, W) float32 px, and None when it is a candidate on every pair or a (B,) bool tensor of the
            pairs it is one on. A subclass without it cannot be instantiated (an abstract method).
        """

    def memory(self, height: int, width: int, batch: int) -> float:
        """Peak bytes beyond the estimator's own per-pixel allowance for ``batch`` pairs (none for DIS and the
        homography, which run one pair at a time on the CPU within it)."""
        return 0.0

    def __eq__(self, other) -> bool:
        return type(self) is type(other)

    def __hash__(self) -> int:
        return hash(type(self))

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


# The registered candidates by name, in the order they were registered (the order a choice lists them in).
CANDIDATES: dict[str, type[Candidate]] = {}


def register_candidate(cls: type[Candidate]) -> type[Candidate]:
    """Class decorator registering a :class:`Candidate` subclass under its ``name``. Raises ValueError for a
    name taken or empty, a class without :meth:`Candidate.flow`, or a requirement that is not registered before
    it."""
    if not cls.name or cls.name in CANDIDATES or cls.name == "none" or "," in cls.name:
        raise ValueError(f"a candidate needs a new name (not 'none', no commas), got {cls.name!r}")
    if getattr(cls, "__abstractmethods__", None):
        raise ValueError(f"candidate {cls.name!r} does not define {', '.join(sorted(cls.__abstractmethods__))}")
    missing = [r for r in cls.requires if r not in CANDIDATES]
    if missing:
        raise ValueError(f"candidate {cls.name!r} requires {missing}, which are not registered")
    CANDIDATES[cls.name] = cls
    return cls
