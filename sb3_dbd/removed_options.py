"""Options that earlier versions of DBD had, and how a model saved with them loads now.

The reasons and figures of each removal are listed in docs/lab/README.md ("Options removed from the API"). A saved
model whose removed options are all at their "off" value loads as before; one that used a removed option, or a removed
auxiliary loss of :data:`REMOVED_AUXILIARY_LOSSES`, is refused with a ``ValueError`` naming it.
``self_prediction_horizon`` / ``self_prediction_coef`` moved into ``auxiliary_losses`` and are migrated, head
included. A model saved when ``use_continuation`` defaulted to True keeps its continuation head. A model saved before
an option of :data:`ADDED_OPTIONS` existed loads with the value it was trained with.
"""

from typing import Any

__all__ = ["ADDED_OPTIONS", "REMOVED_AUXILIARY_LOSSES", "REMOVED_OPTIONS", "migrate_saved_options", "migrate_saved_parameters"]

#: Each removed option with the value that left it off (``None``: a weight, used only with its horizon).
REMOVED_OPTIONS: dict[str, Any] = {
    "overshooting_horizon": 0,
    "overshooting_coef": None,
    "latent_overshooting_horizon": 0,
    "latent_overshooting_coef": None,
    "inverse_dynamics_coef": 0.0,
    "bisim_latent_distance": "l1",
    "bisim_target": "sample",
    "bisim_normalization": "none",
    "bisim_max_norm": None,
    "bisim_distance": "l1",
}

#: Auxiliary losses that were removed: a model saved with one of them in ``auxiliary_losses`` is refused.
REMOVED_AUXILIARY_LOSSES = ("inverse_dynamics",)

#: Each option added after models were saved, with the value that gives the training such a model had: ``load`` gives a
#: model saved without it this value, not the constructor's default, which may differ.
ADDED_OPTIONS: dict[str, Any] = {
    "auxiliary_losses": None,
    "image_shift": 0,
}

_OLD_HEAD = "world_model.self_prediction_head."
_NEW_HEAD = "world_model.auxiliary.self_prediction.head."


def migrate_saved_options(attributes: dict[str, Any]) -> None:
    """
    Bring the attributes of a model saved by an earlier version up to date, in place: drop the removed options left
    off, keep the continuation head of a model saved when it was built by default, move ``self_prediction_horizon`` /
    ``self_prediction_coef`` into ``auxiliary_losses``.

    :param attributes: The algorithm's ``__dict__`` after SB3's ``load`` has filled it from the file.
    :raises ValueError: If the model used a removed option, naming it and what to do.
    """
    policy_kwargs = attributes.get("policy_kwargs")
    if isinstance(policy_kwargs, dict) and "use_continuation" not in policy_kwargs:
        # Saved when the continuation head was built by default.
        attributes["policy_kwargs"] = {**policy_kwargs, "use_continuation": True}
    horizon = attributes.pop("self_prediction_horizon", 0)
    coef = attributes.pop("self_prediction_coef", 1.0)
    if horizon:
        attributes["auxiliary_losses"] = {"self_prediction": {"horizon": int(horizon), "coef": float(coef)}}
    removed = {name: attributes.pop(name) for name in REMOVED_OPTIONS if name in attributes}
    used = [
        f"{name}={value!r}"
        for name, value in removed.items()
        if REMOVED_OPTIONS[name] is not None and value != REMOVED_OPTIONS[name]
    ]
    auxiliary = attributes.get("auxiliary_losses") or {}
    used += [f"auxiliary_losses[{name!r}]" for name in REMOVED_AUXILIARY_LOSSES if name in auxiliary]
    if used:
        raise ValueError(
            f"This model was saved with {', '.join(used)}: that option has been removed from DBD (why: "
            "docs/lab/README.md, 'Options removed from the API'), so the model cannot be loaded with its training "
            "losses. Retrain it without the option, or load it with the sb3-dbd version it was saved with."
        )


def migrate_saved_parameters(state_dict: dict[str, Any]) -> dict[str, Any]:
    """
    :param state_dict: The policy's saved ``state_dict``.
    :return: The same with the self-prediction head of earlier versions renamed to its place in
        ``WorldModel.auxiliary`` (the parameter order, and so the optimizer state, is unchanged).
    """
    return {
        (_NEW_HEAD + key[len(_OLD_HEAD) :] if key.startswith(_OLD_HEAD) else key): value for key, value in state_dict.items()
    }
