"""The Dreamer (v1) baseline: DBD's agent with an observation decoder and no bisimulation term."""

from typing import Any, ClassVar

from stable_baselines3.common.type_aliases import GymEnv

from sb3_dbd.dbd import DBD
from sb3_dbd.policies import DBDPolicy

__all__ = ["Dreamer"]


class Dreamer(DBD):
    """
    The Dreamer (v1) baseline: the same agent with a convolutional observation decoder trained by pixel
    reconstruction and no bisimulation term (``reconstruction_coef=1``, ``bisim_coef=0``), Dreamer v1's KL (3 free
    nats, unbalanced), which the decoder keeps above its floor, and no auxiliary term. Any other :class:`DBD` argument
    is accepted; a non-zero ``bisim_coef`` gives the hybrid.

    :param policy: The policy (see :class:`DBD`).
    :param env: The environment.
    :param bisim_coef: Weight of the bisimulation loss (0).
    :param reconstruction_coef: Weight of the reconstruction loss (1).
    :param kl_free_nats: Floor of the batch-mean KL (3.0, Dreamer v1).
    :param kl_balance: KL balancing ``α`` (0.5: Dreamer v1's plain KL).
    :param auxiliary_losses: Auxiliary world-model losses (None: none, as Dreamer v1; see :class:`DBD`).
    :param kwargs: Other :class:`DBD` arguments.
    """

    _tb_log_name: ClassVar[str] = "Dreamer"

    def __init__(
        self,
        policy: str | type[DBDPolicy],
        env: GymEnv | str | None,
        bisim_coef: float = 0.0,
        reconstruction_coef: float = 1.0,
        kl_free_nats: float = 3.0,
        kl_balance: float = 0.5,
        auxiliary_losses: dict[str, dict[str, Any]] | None = None,
        **kwargs: Any,
    ):
        super().__init__(
            policy,
            env,
            bisim_coef=bisim_coef,
            reconstruction_coef=reconstruction_coef,
            kl_free_nats=kl_free_nats,
            kl_balance=kl_balance,
            auxiliary_losses=auxiliary_losses,
            **kwargs,
        )
