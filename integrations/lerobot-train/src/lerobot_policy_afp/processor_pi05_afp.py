"""pi0.5's own processors (mask features pass through untouched: they are not in the policy's features)."""

from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors


def make_pi05_afp_pre_post_processors(config, dataset_stats=None):  # noqa: ANN001, ANN201
    return make_pi05_pre_post_processors(config, dataset_stats=dataset_stats)
