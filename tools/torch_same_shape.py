#!/usr/bin/env python3
"""PyTorch reference timings on dynamite's own network shapes.

The reference script `torch_dynamite_bench.py` (passed as the first argument) times an LSTM
without an input embedding whose heads see (obs, h). dynamite's LSTM is the study's: an input
embedding (obs + previous action -> 128, ELU), an LSTM 128 -> 128, and heads on h alone
(174,617 parameters at obs 48 / act 12, the same count `dynamite bench-policy` prints). This
wrapper swaps that network in, keeps everything else of the reference script (batches, PPO
update, timing, quiet-machine check), and forwards the remaining arguments to it.

    python tools/torch_same_shape.py PATH/torch_dynamite_bench.py --kinds lstm mlp
"""

import importlib.util
import sys

import torch
import torch.nn as nn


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

    bench.LSTMPolicy = EmbeddedLstm
    sys.argv = [sys.argv[1]] + sys.argv[2:]
    bench.main()


if __name__ == "__main__":
    main()
