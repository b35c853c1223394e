"""Stand-in for Motus's bak/wan/modules/t5.py: ``T5EncoderModel(texts, device) -> [L_i, dim]`` per text."""

import torch
from transformers import AutoTokenizer, UMT5Config, UMT5EncoderModel

TINY_UMT5 = dict(vocab_size=400, d_model=32, d_kv=8, d_ff=64, num_layers=1, num_heads=4,
                 relative_attention_num_buckets=8)


class T5EncoderModel:
    def __init__(self, text_len, dtype=torch.bfloat16, device="cuda", checkpoint_path=None, tokenizer_path=None,
                 shard_fn=None):
        self.text_len, self.dtype, self.device = text_len, dtype, device
        self.model = UMT5EncoderModel(UMT5Config(**TINY_UMT5)).eval().requires_grad_(False)
        self.model.load_state_dict(torch.load(checkpoint_path, map_location="cpu"))
        self.model.to(device=device, dtype=dtype)
        self.tokenizer = AutoTokenizer.from_pretrained(tokenizer_path)

    def __call__(self, texts, device):
        enc = self.tokenizer(texts, padding="max_length", truncation=True, max_length=self.text_len,
                             return_tensors="pt")
        ids, mask = enc.input_ids.to(device), enc.attention_mask.to(device)
        context = self.model(input_ids=ids, attention_mask=mask).last_hidden_state
        return [u[:v] for u, v in zip(context, mask.sum(dim=1).long())]
