"""LeRobot plugin: ``--policy.type=smolvla_afp`` and ``--policy.type=pi05_afp`` for ``lerobot-train``.

``lerobot-train`` calls ``register_third_party_plugins()``, which imports this package (its distribution
name starts with ``lerobot_policy_``); importing the configuration modules registers the two types with
``PreTrainedConfig.register_subclass``. LeRobot then finds the policy classes and processors by its naming
convention (``configuration_X`` -> ``modeling_X.<Name>Policy`` and ``processor_X.make_X_pre_post_processors``).

The policies are SmolVLA / pi0.5 whose training ``forward`` adds ``afp_lam * L_AFP``: with
``afp_mode="pcgrad"`` (the default) it takes the two gradients itself and returns a surrogate loss whose
gradient is the one-sided PCGrad combination, so ``lerobot-train``'s single ``accelerator.backward(loss)``
applies PCGrad (see :mod:`lerobot_policy_afp.afp_fields`); ``"weighted"`` returns the plain weighted sum.
"""

from lerobot_policy_afp.configuration_pi05_afp import PI05AFPConfig
from lerobot_policy_afp.configuration_smolvla_afp import SmolVLAAFPConfig

__all__ = ["SmolVLAAFPConfig", "PI05AFPConfig"]
