"""Function-preserving widening of a trained PWC-Net's decoders and refinement network.

Asks whether the network's capacity limits what it learns without starting from scratch: the wider network
computes exactly the flows of the trained one (up to float rounding) and training goes on from there. Each layer
keeps its trained units at the front of its outputs and gains new units at the end. A trained unit reads only
what it read before: its weights from the new units of the layer below are zero. A new unit reads everything,
through weights drawn as the wider network's own initialisation draws them. So the new units change nothing until
training moves the weights that leave them away from zero; those receive gradients from the first step, as the
new units' activations are not zero. This is the zero-outgoing-weights variant of Net2Net's wider operator
(Chen, Goodfellow and Shlens, ICLR 2016), which splits duplicated units instead.

The feature pyramid is not widened: the cost volume correlates features normalised by moments over their
channels (:func:`nccflow.models.pwc.normalize_features`), which new channels would change.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .pwc import PWCFlow
from .registry import build_model

__all__ = ["widen_decoders"]


def _decoder_input_map(level: int, num_levels: int, old_ctx: int, new_ctx: int, rest: int) -> Tensor:
    """Where each input channel of an old decoder's first layer sits in the new one's: ``[context, flow, cost,
    features]`` below the coarsest level (the context grows from ``old_ctx`` to ``new_ctx``), ``[cost, features]``
    at the coarsest (``rest`` channels: flow, cost volume and features, or cost volume and features)."""
    if level == num_levels:
        return torch.arange(rest)
    return torch.cat([torch.arange(old_ctx), new_ctx + torch.arange(rest)])


def _dense_map(old_widths: list[int], new_widths: list[int], base_map: Tensor) -> Tensor:
    """The input map of a dense layer whose input is ``[y_{k-1}, ..., y_0, x]`` (newest first, as
    :class:`nccflow.models.pwc.FlowDecoder` concatenates): old channel positions -> new ones."""
    parts, offset = [], 0
    for old, new in zip(reversed(old_widths), reversed(new_widths)):
        parts.append(offset + torch.arange(old))
        offset += new
    parts.append(offset + base_map)
    return torch.cat(parts)


@torch.no_grad()
def _copy_conv(old: nn.Conv2d | nn.ConvTranspose2d, new: nn.Conv2d | nn.ConvTranspose2d, in_map: Tensor) -> None:
    """Trained units into the front of ``new``'s outputs: their weights at the input positions ``in_map``, zero
    from every other (new) input; new units keep ``new``'s initialisation."""
    transposed = isinstance(old, nn.ConvTranspose2d)
    w_old = old.weight.transpose(0, 1) if transposed else old.weight  # (out, in, kh, kw)
    w_new = new.weight.transpose(0, 1) if transposed else new.weight  # a view: writes reach new.weight
    n_out, n_in = w_old.shape[:2]
    if in_map.numel() != n_in:
        raise ValueError(f"widening: {n_in} trained inputs, {in_map.numel()} mapped")
    w_new[:n_out] = 0
    w_new[:n_out, in_map] = w_old
    if old.bias is not None:
        new.bias[:n_out] = old.bias


def widen_decoders(model: PWCFlow, options: dict, decoder_widths, refine_widths, seed: int = 0) -> tuple[PWCFlow,
                                                                                                            dict]:
    """A wider copy of a trained :class:`~nccflow.models.pwc.PWCFlow` that computes the same flows.

    Not in the NccFlow paper: a tool of the training campaign (``docs/distillation.md``) to measure whether a
    larger network learns more from where a small one stopped (module docstring for how units are added).

    Args:
        model: the trained network, built from ``options`` (as a checkpoint stores them).
        options: its constructor options (:func:`nccflow.models.build_model` ``"pwc"``).
        decoder_widths: the new dense decoder widths, one per layer, each at least the old one.
        refine_widths: the new refinement widths, likewise (ignored when the network has no refinement).
        seed: seeds the new units' initial weights.

    Returns:
        ``(wider, wider_options)``: the new network in evaluation mode and its options. For every (B, 3, H, W)
        pair it returns the same list of flows as ``model`` (each (B, 2, h, w), px), equal to float rounding.

    Raises:
        ValueError: a width list of another length, or a width below the trained one.
    """
    old_dec = [layer[0].out_channels for layer in model.decoders[str(model.num_levels)].layers]
    old_ref = [] if model.refinement is None else [m[0].out_channels for m in model.refinement.body[:-1]]
    decoder_widths = list(decoder_widths)
    refine_widths = list(refine_widths) if model.refinement is not None else old_ref
    for name, old, new in (("decoder_widths", old_dec, decoder_widths), ("refine_widths", old_ref, refine_widths)):
        if len(new) != len(old) or any(n < o for n, o in zip(new, old)):
            raise ValueError(f"widen_decoders: {name} must have {len(old)} entries, each at least {old}; got {new}")
    new_options = {**options, "decoder_widths": decoder_widths}
    if model.refinement is not None:
        new_options["refine_widths"] = refine_widths
    with torch.random.fork_rng(devices=[]):  # seeds the new units without touching the caller's random state
        torch.manual_seed(seed)
        wider = build_model("pwc", **new_options)
    wider.pyramid.load_state_dict(model.pyramid.state_dict())
    old_ctx, new_ctx = old_dec[-1], decoder_widths[-1]
    for level, old_decoder in model.decoders.items():
        new_decoder = wider.decoders[level]
        first = old_decoder.layers[0][0].in_channels
        rest = first if int(level) == model.num_levels else first - old_ctx
        base = _decoder_input_map(int(level), model.num_levels, old_ctx, new_ctx, rest)
        for k, (old_layer, new_layer) in enumerate(zip(old_decoder.layers, new_decoder.layers)):
            _copy_conv(old_layer[0], new_layer[0], _dense_map(old_dec[:k], decoder_widths[:k], base))
        head_map = (_dense_map(old_dec, decoder_widths, base) if old_decoder.dense_head
                    else torch.arange(old_ctx))
        _copy_conv(old_decoder.to_flow[0], new_decoder.to_flow[0], head_map)
        if level in model.context_up:
            _copy_conv(model.context_up[level], wider.context_up[level], torch.arange(old_ctx))
    if model.refinement is not None:
        in_map = torch.cat([torch.arange(old_ctx), new_ctx + torch.arange(2)])
        for old_layer, new_layer in zip(model.refinement.body, wider.refinement.body):
            _copy_conv(old_layer[0], new_layer[0], in_map)
            in_map = torch.arange(old_layer[0].out_channels)
    return wider.eval(), new_options
