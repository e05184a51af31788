"""PyTorch mirror of `cip bench sac`: SAC updates at the same shapes and threads as ours.

One update: the critic target from the actor on s' and the twin target critics, the twin
critics' MSE step, the reparameterised actor step (min Q - alpha log pi, tanh-Normal with
std = softplus + 1e-4, ELU actor, ReLU critics), Polyak targets every 2 updates, Adam lr
3e-4 everywhere. With --cip, also the Gaussian inverse model q(a | s, s') (its fit, and its
log-likelihood in the actor's objective) and causal weights on the per-dimension terms.
Prints one JSON line with ms per update.
"""

import argparse
import json
import math
import time

import torch
from torch import nn
from torch.nn import functional as F


def mlp(i, hidden, o, act):
    layers, last = [], i
    for h in hidden:
        layers += [nn.Linear(last, h), act()]
        last = h
    return nn.Sequential(*layers, nn.Linear(last, o))


def gaussian_dims(y, mean, std):
    return -0.5 * ((y - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--state", type=int, default=17)
    p.add_argument("--action", type=int, default=6)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cip", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    S, A, H = a.state, a.action, [a.hidden, a.hidden]
    actor = mlp(S, H, 2 * A, nn.ELU)
    q1, q2 = mlp(S + A, H, 1, nn.ReLU), mlp(S + A, H, 1, nn.ReLU)
    t1, t2 = mlp(S + A, H, 1, nn.ReLU), mlp(S + A, H, 1, nn.ReLU)
    t1.load_state_dict(q1.state_dict())
    t2.load_state_dict(q2.state_dict())
    inverse = mlp(2 * S, H, 2 * A, nn.ELU)
    opt_a = torch.optim.Adam(actor.parameters(), 3e-4)
    opt_q = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), 3e-4)
    opt_i = torch.optim.Adam(inverse.parameters(), 3e-4)
    w = torch.ones(A)
    s, act, s1 = torch.randn(a.batch, S), torch.rand(a.batch, A) * 2 - 1, torch.randn(a.batch, S)
    r, c = torch.randn(a.batch), torch.ones(a.batch)
    alpha, gamma, tau = 0.2, 0.99, 0.005

    def sample(x):
        mean, std = actor(x).split(A, -1)
        std = F.softplus(std) + 1e-4
        eps = torch.randn_like(mean)
        u = mean + std * eps
        logp = gaussian_dims(u, mean, std) - 2 * (math.log(2) - u - F.softplus(-2 * u))
        return torch.tanh(u), logp

    def update(k):
        with torch.no_grad():
            a1, lp1 = sample(s1)
            x1 = torch.cat([s1, a1], -1)
            soft = torch.min(t1(x1), t2(x1)).squeeze(1) - alpha * (lp1 * w).sum(-1)
            target = r + gamma * c * soft
        x = torch.cat([s, act], -1)
        lq = 0.5 * (F.mse_loss(q1(x).squeeze(1), target) + F.mse_loss(q2(x).squeeze(1), target))
        opt_q.zero_grad()
        lq.backward()
        opt_q.step()
        a0, lp0 = sample(s)
        xa = torch.cat([s, a0], -1)
        bonus = -(lp0 * w).sum(-1)
        if a.cip:
            mean, std = inverse(torch.cat([s, s1], -1)).split(A, -1)
            bonus = bonus + (gaussian_dims(a0, mean, F.softplus(std) + 1e-3) * w).sum(-1)
        la = -(torch.min(q1(xa), q2(xa)).squeeze(1) + alpha * bonus).mean()
        opt_a.zero_grad()
        la.backward()
        opt_a.step()
        if a.cip:
            mean, std = inverse(torch.cat([s, s1], -1)).split(A, -1)
            li = -gaussian_dims(act, mean, F.softplus(std) + 1e-3).sum(-1).mean()
            opt_i.zero_grad()
            li.backward()
            opt_i.step()
        if k % 2 == 1:
            with torch.no_grad():
                for q, t in ((q1, t1), (q2, t2)):
                    for pq, pt in zip(q.parameters(), t.parameters()):
                        pt.mul_(1 - tau).add_(tau * pq)

    update(1)
    start = time.perf_counter()
    for k in range(a.steps):
        update(k)
    print(json.dumps({"ms_per_step": (time.perf_counter() - start) * 1e3 / a.steps}))


if __name__ == "__main__":
    main()
