"""Stand-in for Motus's bak/wan/modules/model.py: Wan self-attention with the trimodal MoT branch."""

import torch
import torch.nn as nn
import torch.nn.functional as F

from afp_adapters.motus.tiny import RMSNorm, rope_apply, timestep_embedding  # noqa: F401  (rope_apply: module attr)


def sinusoidal_embedding_1d(dim, position):
    return timestep_embedding(dim, position)


def _attend(q, k, v):
    """flash_attention(q, k, v) with [B, L, n, d] tensors (SDPA here)."""
    return F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)).transpose(1, 2)


class WanSelfAttention(nn.Module):
    def __init__(self, dim, num_heads, window_size=(-1, -1), qk_norm=True, eps=1e-6):
        super().__init__()
        self.dim, self.num_heads, self.head_dim = dim, num_heads, dim // num_heads
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_q = RMSNorm(dim, eps=eps) if qk_norm else nn.Identity()
        self.norm_k = RMSNorm(dim, eps=eps) if qk_norm else nn.Identity()

    def forward(self, x, seq_lens, grid_sizes, freqs, action_q=None, action_k=None, action_v=None,
                und_q=None, und_k=None, und_v=None, attn_mask=None):
        b, s, n, d = *x.shape[:2], self.num_heads, self.head_dim
        q = self.norm_q(self.q(x)).view(b, s, n, d)
        k = self.norm_k(self.k(x)).view(b, s, n, d)
        v = self.v(x).view(b, s, n, d)
        q, k = rope_apply(q, grid_sizes, freqs), rope_apply(k, grid_sizes, freqs)
        qs, ks, vs, lens = [q], [k], [v], [s]
        for eq, ek, ev in ((action_q, action_k, action_v), (und_q, und_k, und_v)):
            if eq is not None:
                qs.append(eq), ks.append(ek), vs.append(ev), lens.append(eq.shape[1])
        q_cat, k_cat, v_cat = torch.cat(qs, 1), torch.cat(ks, 1), torch.cat(vs, 1)
        if isinstance(attn_mask, dict):
            out = self._dict_mask_attention(q_cat, k_cat, v_cat, attn_mask)
        elif attn_mask is None:
            out = _attend(q_cat, k_cat, v_cat)
        else:
            out = F.scaled_dot_product_attention(q_cat.transpose(1, 2), k_cat.transpose(1, 2), v_cat.transpose(1, 2),
                                                 attn_mask=attn_mask).transpose(1, 2)
        parts = list(out.split(lens, dim=1))
        y = self.o(parts[0].flatten(2))
        return y, (parts[1] if action_q is not None else None), (parts[-1] if und_q is not None else None)

    @staticmethod
    def _dict_mask_attention(q_cat, k_cat, v_cat, m):
        """Motus's dict masks as separate attention calls over index sets (prefix, then future chunks)."""
        lv, la, lu = int(m["video_token_len"]), int(m["action_token_len"]), int(m["und_token_len"])
        pv, fa0, fa1 = int(m["prefix_video_token_len"]), int(m["future_action_start"]), int(m["future_action_end"])
        total = lv + la + lu
        r = lambda a, b: list(range(a, b))  # noqa: E731
        prefix = r(0, min(pv, lv)) + r(lv, lv + fa0) + r(lv + la, total)
        future = r(pv, lv) + r(lv + fa0, lv + fa1)
        if not future:
            return _attend(q_cat, k_cat, v_cat)
        out = torch.empty_like(q_cat)
        p = torch.tensor(prefix)
        out[:, p] = _attend(q_cat[:, p], k_cat[:, p], v_cat[:, p])
        chunks = m.get("future_chunk_ranges") or [] if m["type"] == "extended_chunk_causal" else []
        seen, done = prefix, False
        for cr in chunks:
            idx = r(cr.get("video_start", 0), cr.get("video_end", 0)) + r(cr.get("action_start", 0), cr.get("action_end", 0))
            if not idx:
                continue
            keys = torch.tensor(seen + idx)
            out[:, torch.tensor(idx)] = _attend(q_cat[:, torch.tensor(idx)], k_cat[:, keys], v_cat[:, keys])
            seen, done = seen + idx, True
        if not done:
            f = torch.tensor(future)
            out[:, f] = _attend(q_cat[:, f], k_cat, v_cat)
        return out
