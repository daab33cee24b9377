"""
The training update of a :class:`~sb3_dbd.dbd.DBD` model compiled with ``torch.compile`` loop by loop, and on a GPU
replayed as CUDA graphs (``mode="reduce-overhead"``).

An update launches thousands of small operations: the ``T`` steps of filtering and the ``H`` imagined steps, forward
and backward. :func:`compile_update` compiles each of these loops whole (one graph for the ``T`` filtering steps, one
for the ``H`` imagined steps with the actor inside, their backward passes included), the encoder, and the three
optimizer steps. The heads, the losses and the critic are a few large operations each and stay eager. With
``mode="reduce-overhead"`` torch.compile records every graph as a CUDA graph and replays it, so that an update costs
a few dozen launches instead of thousands. Shapes are static (``batch_size × sequence_length`` windows), so each graph
is compiled once.
"""

from typing import TYPE_CHECKING, Any

import torch as th

if TYPE_CHECKING:
    from sb3_dbd.dbd import DBD

__all__ = ["CUDA_GRAPH_MODES", "compile_update"]

#: ``torch.compile`` modes that record CUDA graphs: they need the model on a CUDA device.
CUDA_GRAPH_MODES = ("reduce-overhead", "max-autotune")


def compile_update(model: "DBD", mode: str | None = None, **compile_kwargs: Any) -> None:
    """
    Compile ``model``'s training update in place: :meth:`~sb3_dbd.world_model.WorldModel.embed`, the whole
    :meth:`~sb3_dbd.world_model.RSSM.observe` and :meth:`~sb3_dbd.world_model.RSSM.imagine` loops, and the
    ``step`` of the world-model, actor and critic optimizers. Parameters, ``state_dict`` and the optimizer states are
    unchanged; with the eager random numbers (below) an update gives the eager values up to floating-point
    reassociation. Acting (:meth:`~sb3_dbd.policies.DBDPolicy.predict`) stays eager.

    :param model: A DBD or Dreamer model whose networks are built.
    :param mode: ``torch.compile`` mode: None (its default), ``"default"``, or ``"reduce-overhead"`` /
        ``"max-autotune"``, which record CUDA graphs and so need ``model.device`` to be a CUDA device.
    :param compile_kwargs: Other keyword arguments of ``torch.compile``, e.g. ``backend="aot_eager"`` (traced graphs
        run by eager kernels: the eager values exactly) or ``options={"fallback_random": True}`` (inductor draws the
        eager random numbers; by default it draws its own, from the same distributions).
    :raises ValueError: If ``mode`` records CUDA graphs and the model is not on a CUDA device, or the update is already
        compiled (by this function or by ``torch_compile``).
    """
    if mode in CUDA_GRAPH_MODES and model.device.type != "cuda":
        raise ValueError(
            f"compile_update(mode={mode!r}) records CUDA graphs and needs a model on a CUDA device, but the model is on "
            f"{model.device}: use mode='default' on this device, or create the model with device='cuda'"
        )
    if model.torch_compile or getattr(model.world_model, "compiled_update_mode", None) is not None:
        raise ValueError(
            "the model's update is already compiled (torch_compile or an earlier compile_update); "
            "create the model with torch_compile=False and call compile_update once"
        )
    kwargs = dict(compile_kwargs) if mode is None else dict(compile_kwargs, mode=mode)
    world_model = model.world_model
    embed = th.compile(world_model.embed, **kwargs)
    if mode in CUDA_GRAPH_MODES:
        # Each update opens a new CUDA-graph step: the encoder is the first compiled call of an update.
        def embed_in_a_new_step(observations: th.Tensor) -> th.Tensor:
            th.compiler.cudagraph_mark_step_begin()
            return embed(observations)

        world_model.embed = embed_in_a_new_step  # type: ignore[method-assign]
    else:
        world_model.embed = embed  # type: ignore[method-assign]
    world_model.rssm.observe = th.compile(world_model.rssm.observe, **kwargs)  # type: ignore[method-assign]
    world_model.rssm.imagine = th.compile(world_model.rssm.imagine, **kwargs)  # type: ignore[method-assign]
    for network in (world_model, model.actor, model.critic):
        network.optimizer.step = th.compile(network.optimizer.step, **kwargs)  # type: ignore[method-assign]
    #: The mode of :func:`compile_update` (absent: not compiled); kept off the ``state_dict`` and the saved data.
    world_model.compiled_update_mode = mode or "default"
