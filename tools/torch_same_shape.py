#!/usr/bin/env python3
"""PyTorch reference timings on dynamite's own network shapes.

The reference script `torch_dynamite_bench.py` (passed as the first argument) times an LSTM
without an input embedding whose heads see (obs, h). dynamite's LSTM is the study's: an input
embedding (obs + previous action -> 128, ELU), an LSTM 128 -> 128, and heads on h alone
(174,617 parameters at obs 48 / act 12). That is the study's LSTM, `--set model.heads=pooled
--set 'model.head_layers=[128]'`; the `lstm` preset's heads are now the MLP's networks over
[o_t ; h_t], which these timings do not cover.

The reference DynaMITE differs from dynamite's too: one linear layer for the whole latent, ReLU
feed-forward, single-layer embeddings and four auxiliary targets fewer. dynamite's (350,652
parameters, paper heads `[o_t ; z]`): two-layer ELU embeddings (obs -> 64 -> 64, act -> 32 -> 32),
a projection to 128 with sinusoidal positions, two post-norm encoder layers (4 heads, GELU
feed-forward 256), a mean pool, one ELU MLP per factor (128 -> 64 -> 4, 6, 6, 4, 4) whose outputs
are concatenated under tanh into z (24), auxiliary heads z_k -> 32 -> (1, 4, 3, 2, 1), and ELU
policy and value heads on [o_t ; z] (72 -> 128 -> 12 and -> 1). `dynamite` runs it with
PyTorch's stock encoder layer, `dynamite_sdpa` with one fused qkv linear and
`scaled_dot_product_attention`.

This wrapper swaps those networks in, keeps everything else of the reference script (batches,
PPO update, timing, quiet-machine check), and forwards the remaining arguments to it.

    python tools/torch_same_shape.py PATH/torch_dynamite_bench.py --kinds lstm dynamite dynamite_sdpa
"""

import importlib.util
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

FACTOR_LATENT = (4, 6, 6, 4, 4)
FACTOR_TARGETS = (1, 4, 3, 2, 1)


def load(path):
    spec = importlib.util.spec_from_file_location("torch_dynamite_bench", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main():
    bench = load(sys.argv[1])

    class EmbeddedLstm(nn.Module):
        def __init__(self, hidden=128):
            super().__init__()
            self.embed = nn.Sequential(nn.Linear(bench.OBS + bench.ACT, hidden), nn.ELU())
            self.rnn = nn.LSTM(hidden, hidden, num_layers=1, batch_first=True)
            self.pi = bench.head(hidden, 128, bench.ACT)
            self.v = bench.head(hidden, 128, 1)
            self.log_std = nn.Parameter(torch.zeros(bench.ACT))

        def forward(self, batch):
            x = self.embed(torch.cat([batch["obs_seq"], batch["act_seq"]], dim=-1))
            h, _ = self.rnn(x, batch.get("state"))
            return self.pi(h), self.v(h).squeeze(-1), []

    def elu_mlp(inp, hidden, out):
        return nn.Sequential(nn.Linear(inp, hidden), nn.ELU(), nn.Linear(hidden, out))

    class SdpaLayer(nn.Module):
        """Post-norm encoder layer, GELU (tanh) feed-forward, attention by SDPA."""

        def __init__(self, d_model, nhead, ff):
            super().__init__()
            self.h = nhead
            self.qkv = nn.Linear(d_model, 3 * d_model)
            self.out = nn.Linear(d_model, d_model)
            self.ff1 = nn.Linear(d_model, ff)
            self.ff2 = nn.Linear(ff, d_model)
            self.n1 = nn.LayerNorm(d_model)
            self.n2 = nn.LayerNorm(d_model)

        def forward(self, x):
            b, t, d = x.shape
            q, k, v = self.qkv(x).view(b, t, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4).unbind(0)
            a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, t, d)
            x = self.n1(x + self.out(a))
            return self.n2(x + self.ff2(F.gelu(self.ff1(x), approximate="tanh")))

    class SameShapeDynamite(nn.Module):
        def __init__(self, d_model=128, nhead=4, ff=256, layers=2, attn="stock"):
            super().__init__()
            self.obs_emb = elu_mlp(bench.OBS, 64, 64)
            self.act_emb = elu_mlp(bench.ACT, 32, 32)
            self.proj = nn.Linear(96, d_model)
            self.register_buffer("pos", bench.sinusoid_table(bench.HIST, d_model))
            if attn == "stock":
                layer = nn.TransformerEncoderLayer(d_model, nhead, ff, dropout=0.0, activation="gelu",
                                                   batch_first=True)
                self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
            else:
                self.encoder = nn.Sequential(*[SdpaLayer(d_model, nhead, ff) for _ in range(layers)])
            self.latent_heads = nn.ModuleList([elu_mlp(d_model, 64, k) for k in FACTOR_LATENT])
            self.aux = nn.ModuleList([elu_mlp(k, 32, t) for k, t in zip(FACTOR_LATENT, FACTOR_TARGETS)])
            z_dim = sum(FACTOR_LATENT)
            self.pi = elu_mlp(bench.OBS + z_dim, 128, bench.ACT)
            self.v = elu_mlp(bench.OBS + z_dim, 128, 1)
            self.log_std = nn.Parameter(torch.zeros(bench.ACT))

        def forward(self, batch):
            obs_hist, act_hist = batch["obs_hist"], batch["act_hist"]
            tok = torch.cat([self.obs_emb(obs_hist), self.act_emb(act_hist)], dim=-1)
            pooled = self.encoder(self.proj(tok) + self.pos).mean(dim=1)
            z = torch.tanh(torch.cat([h(pooled) for h in self.latent_heads], dim=-1))
            parts = torch.split(z, FACTOR_LATENT, dim=-1)
            aux = [h(p) for h, p in zip(self.aux, parts)]
            x = torch.cat([obs_hist[:, -1], z], dim=-1)
            return self.pi(x), self.v(x).squeeze(-1), aux

    bench.LSTMPolicy = EmbeddedLstm
    bench.DynaMITE = SameShapeDynamite
    bench.AUX_DIMS = FACTOR_TARGETS
    sys.argv = [sys.argv[1]] + sys.argv[2:]
    bench.main()


if __name__ == "__main__":
    main()
