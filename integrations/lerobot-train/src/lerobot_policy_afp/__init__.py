"""LeRobot plugin: ``--policy.type=smolvla_afp`` and ``--policy.type=pi05_afp`` for ``lerobot-train``.

``lerobot-train`` calls ``register_third_party_plugins()``, which imports this package (its distribution
name starts with ``lerobot_policy_``); importing the configuration modules registers the two types with
``PreTrainedConfig.register_subclass``. LeRobot then finds the policy classes and processors by its naming
convention (``configuration_X`` -> ``modeling_X.<Name>Policy`` and ``processor_X.make_X_pre_post_processors``).

The policies are SmolVLA / pi0.5 whose training ``forward`` returns ``L_act + afp_lam * L_AFP`` (the
weighted form). One-sided PCGrad needs two gradients per step, which ``lerobot-train``'s single
``backward()`` cannot give: use ``afp finetune`` for PCGrad.
"""

from lerobot_policy_afp.configuration_pi05_afp import PI05AFPConfig
from lerobot_policy_afp.configuration_smolvla_afp import SmolVLAAFPConfig

__all__ = ["SmolVLAAFPConfig", "PI05AFPConfig"]
