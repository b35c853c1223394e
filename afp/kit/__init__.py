"""The public adapter kit: everything an afp adapter needs, first-party or third-party alike.

An adapter imports from here and from :mod:`afp.protocol`, nothing else of afp (a test walks the imports).

- protocol types: :class:`TokenGrid`, :class:`ViewGrid`, :class:`ImageFit`, :class:`AdapterInfo`,
  :class:`AdapterOutput`, :data:`PROTOCOL_VERSION`;
- :class:`AdapterBase` (``forward`` = the policy's own loss inside ``attention_capture``) and :func:`recording`;
- :class:`AttentionRecord`: the one reduction of recorded attention to a-bar, with a float64 reference mode;
- the attention probe for fused kernels (:func:`probe_attention`, :func:`causal_row_mask`,
  :func:`outside_checkpoint`, :func:`in_backward`) and the gradient-path check :func:`check_capture_has_grad`;
- hooks and instance patches that never outlive their block (:func:`forward_pre_hooks`, :func:`forward_hooks`,
  :func:`patched_attributes`); per-policy state (:class:`PolicyStates`) and :func:`unwrap_policy`;
- per-sample random draws that do not depend on the process split (:func:`sample_seeds`,
  :func:`seeded_sampling`, :func:`per_sample_rows`, :func:`current_sample_seeds`);
- :func:`named_trainable`, :func:`require_package` (optional dependencies with an install hint);
- tiny builds: :class:`TinyCase`, :func:`toy_case`; size specs from ``policy.tiny`` and the sizes file in
  :mod:`afp.kit.tiny`; LeRobot policy I/O lives in :mod:`afp.kit.lerobot`, and what LeRobot's
  PaliGemma-with-expert policies (pi0, pi0.5) share in :mod:`afp.kit.paligemma`.
"""

from __future__ import annotations

from afp.extras import MissingExtraError, require_package
from afp.kit.base import AdapterBase, batch_size_of, plain_info, recording
from afp.kit.draws import current_sample_seeds, per_sample_rows, sample_seeds, seeded_sampling
from afp.kit.hooks import forward_hooks, forward_pre_hooks, patched_attributes
from afp.kit.probe import (
    causal_row_mask,
    check_capture_has_grad,
    flex_probe_attention,
    in_backward,
    outside_checkpoint,
    probe_attention,
    probe_attention_rows,
    sdpa_probe_attention,
)
from afp.kit.record import AttentionRecord
from afp.kit.reduce import check_key_length, reduce_action_rows, requires_grad_any, view_column_slices
from afp.kit.state import PolicyStates, unwrap_policy
from afp.kit.toy import TinyCase, toy_batch, toy_case, toy_dataset
from afp.protocol import (
    PROTOCOL_VERSION,
    AdapterInfo,
    AdapterOutput,
    ImageFit,
    TokenGrid,
    ViewGrid,
    check_attention,
    named_trainable,
)

__all__ = [
    "PROTOCOL_VERSION", "AdapterBase", "AdapterInfo", "AdapterOutput", "AttentionRecord", "ImageFit",
    "MissingExtraError", "PolicyStates", "TinyCase", "TokenGrid", "ViewGrid", "batch_size_of", "causal_row_mask",
    "check_attention", "check_capture_has_grad", "current_sample_seeds", "per_sample_rows", "sample_seeds",
    "seeded_sampling", "check_key_length", "flex_probe_attention", "forward_hooks", "forward_pre_hooks",
    "in_backward", "named_trainable", "outside_checkpoint", "patched_attributes", "plain_info", "probe_attention",
    "probe_attention_rows", "recording", "reduce_action_rows", "sdpa_probe_attention", "require_package", "requires_grad_any", "toy_batch",
    "toy_case", "toy_dataset", "unwrap_policy", "view_column_slices",
]

# The error root, the plugin hook marker, the registry and the AFP loss pieces: what plugins and integrations
# (e.g. integrations/lerobot-train, which combines the PCGrad pieces in its own forward) need besides capture,
# so they too import nothing of afp outside the kit.
from afp.errors import AfpError, UserError  # noqa: E402
from afp.grounding import afp_loss, pool_mask_to_grid  # noqa: E402
from afp.hookspecs import hookimpl  # noqa: E402
from afp.pcgrad import Gram, afp_backward, gramian, is_conflict, pcgrad_coefficients, take_grads  # noqa: E402
from afp.plugins import get_adapter  # noqa: E402

__all__ += ["AfpError", "Gram", "UserError", "afp_backward", "afp_loss", "get_adapter", "gramian", "hookimpl", "is_conflict",
            "pcgrad_coefficients", "pool_mask_to_grid", "take_grads"]
