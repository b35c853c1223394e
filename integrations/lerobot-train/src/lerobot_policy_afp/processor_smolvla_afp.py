"""SmolVLA's own processors (mask features pass through untouched: they are not in the policy's features)."""

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors


def make_smolvla_afp_pre_post_processors(config, dataset_stats=None):  # noqa: ANN001, ANN201
    return make_smolvla_pre_post_processors(config, dataset_stats=dataset_stats)
