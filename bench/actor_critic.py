"""PyTorch mirror of `cip bench actor-critic`: one CIP actor-critic update in imagination at the
same shapes and thread count as ours. Every posterior state of a B x T batch starts an H = 15
step rollout under the four blocks' priors, half of them with the an and nn blocks of another
start (the counterfactual swap); the reward is r + alpha (log q(a | s_ar, s'_ar) - log pi(a)).
The actor steps on the lambda-returns through the dynamics, the value regresses on them, and
the inverse model q takes one maximum-likelihood step on real transitions. Each step clips its
gradients at 100 and uses Adam. The world model is frozen, as Dreamer's PyTorch ports freeze
it during imagination. Prints one JSON line: ms per update.
"""

import math

import torch
from timing import parser, phase, report
from torch.nn import functional as F

from world_model import BLOCKS, READS, WorldModel, dist, mlp

HORIZON, GAMMA, LAMBDA, ENTROPY, ALPHA, AUG_RATIO = 15, 0.99, 0.95, 1e-3, 0.2, 0.5
HIDDEN, INVERSE_HIDDEN, ACTOR_MIN_STD, INVERSE_MIN_STD = [400, 400, 400], [256, 256], 1e-4, 1e-3
FULL = sum(d + s for d, s in BLOCKS.values())
AR = sum(BLOCKS["ar"])


def feature(h, z, blocks=BLOCKS):
    return torch.cat([torch.cat([h[k], z[k]], -1) for k in blocks], -1)


def gaussian(raw, dim, min_std):
    mean, std = raw.split(dim, -1)
    return mean, F.softplus(std) + min_std


def log_normal(x, mean, std):
    return (-0.5 * ((x - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def log_tanh_jacobian(u):
    return (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)


def prior_step(wm, h, z, action):
    h_next, z_next = {}, {}
    for k in BLOCKS:
        reads, takes = READS[k]
        inp = torch.cat([z[r] for r in reads] + ([action] if takes else []), -1)
        h_next[k] = wm.gru[k](F.elu(wm.inp[k](inp)), h[k])
        mean, std = dist(wm.prior[k](h_next[k]), BLOCKS[k][1])
        z_next[k] = mean + std * torch.randn_like(std)
    return h_next, z_next


def swap(h, z, n):
    """The an and nn blocks of a fraction AUG_RATIO of the rows from another row."""
    partner = torch.arange(n, device=h["ar"].device)
    rows = torch.randperm(n, device=partner.device)[: round(AUG_RATIO * n)]
    other = torch.randint(0, n - 1, (rows.numel(),), device=partner.device)
    partner[rows] = other + (other >= rows).long()
    h, z = dict(h), dict(z)
    for k in ("an", "nn"):
        h[k], z[k] = h[k][partner], z[k][partner]
    return h, z


def imagine(wm, actor, h, z, action_dim):
    """The rollout: s_0 .. s_H as (h, z), the actor's features, actions, log pi and rewards."""
    states, feats, actions, log_pis, rewards = [(h, z)], [feature(h, z)], [], [], []
    for _ in range(HORIZON):
        with phase("policy"):
            mean, std = gaussian(actor(feats[-1]), action_dim, ACTOR_MIN_STD)
            u = mean + std * torch.randn_like(std)
            action = torch.tanh(u)
            log_pi = log_normal(u, mean, std) - log_tanh_jacobian(u)
        with phase("dynamics"):
            h, z = prior_step(wm, h, z, action)
        with phase("heads"):
            rewards.append(wm.reward(feature(h, z, ("ar", "nr"))).squeeze(1))
        states.append((h, z))
        actions.append(action)
        log_pis.append(log_pi)
        feats.append(feature(h, z))
    return states, feats, actions, log_pis, rewards


def empowerment(inverse, states, actions, log_pis, action_dim):
    """E_t = log q(a_t | s_t, s_t+1) - log pi(a_t | s_t) along the rollout."""
    ar = [feature(h, z, ["ar"]) for h, z in states]
    return [
        log_normal(a, *gaussian(inverse(torch.cat([ar[t], ar[t + 1]], -1)), action_dim, INVERSE_MIN_STD)) - log_pi
        for t, (a, log_pi) in enumerate(zip(actions, log_pis, strict=True))
    ]


def lambda_returns(rewards, values):
    nxt, out = values[-1], [None] * len(rewards)
    for t in reversed(range(len(rewards))):
        nxt = rewards[t] + GAMMA * ((1 - LAMBDA) * values[t + 1] + LAMBDA * nxt)
        out[t] = nxt
    return torch.stack(out)


def clipped_step(opt, loss, params):
    """Gradients for `params` alone (the frozen world model and q get none), clipped, one step."""
    opt.zero_grad(set_to_none=True)
    with phase("backward"):
        loss.backward(inputs=params)
    with phase("clip"):
        torch.nn.utils.clip_grad_norm_(params, 100.0)
    with phase("adam"):
        opt.step()


def update(nets, opts, start, real, action_dim):
    wm, actor, value, target, inverse = nets
    with phase("swap"):
        h, z = swap(*start, start[0]["ar"].shape[0])
    with phase("rollout"):
        states, feats, actions, log_pis, rewards = imagine(wm, actor, h, z, action_dim)
    with phase("empowerment"):
        emps = empowerment(inverse, states, actions, log_pis, action_dim)
        rewards = [r + ALPHA * e for r, e in zip(rewards, emps, strict=True)]
    with phase("values and returns"):
        n = feats[0].shape[0]
        features = torch.cat(feats)
        with phase("value forward"):
            slow = target(features).view(HORIZON + 1, n)
            predicted = value(features[: HORIZON * n].detach()).view(HORIZON, n)
        with phase("lambda-returns"):
            ret = lambda_returns(rewards, list(slow))
        entropy = -torch.stack(log_pis)
        actor_loss = -(ret.mean() + ENTROPY * entropy.mean())
        value_loss = 0.5 * (predicted - ret.detach()).pow(2).mean()
    with phase("actor step"):
        clipped_step(opts[0], actor_loss, list(actor.parameters()))
    with phase("value step"):
        clipped_step(opts[1], value_loss, list(value.parameters()))
    with phase("inverse step"):
        s, s_next, a = real
        with phase("forward"):
            dist = gaussian(inverse(torch.cat([s, s_next], -1)), action_dim, INVERSE_MIN_STD)
            inverse_loss = -log_normal(a, *dist).mean()
        opts[2].zero_grad(set_to_none=True)
        with phase("backward"):
            inverse_loss.backward()
        with phase("adam"):
            opts[2].step()


def main() -> None:
    args = parser(__doc__).parse_args()
    device, a_dim = torch.device(args.device), args.action_dim
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    wm = WorldModel(a_dim).to(device).requires_grad_(False)
    actor = mlp(FULL, HIDDEN, 2 * a_dim).to(device)
    value, target = mlp(FULL, HIDDEN, 1).to(device), mlp(FULL, HIDDEN, 1).to(device)
    target.load_state_dict(value.state_dict())
    target.requires_grad_(False)
    inverse = mlp(2 * AR, INVERSE_HIDDEN, 2 * a_dim).to(device)

    def adam(net, lr):
        return torch.optim.Adam(net.parameters(), lr=lr, eps=1e-5)

    opts = (adam(actor, 8e-5), adam(value, 8e-5), adam(inverse, 3e-4))
    # Posterior states of the batch (values do not change the work), and its real transitions.
    n, real_n = args.batch * args.length, args.batch * (args.length - 1)
    start = tuple({k: torch.randn(n, BLOCKS[k][i], device=device) for k in BLOCKS} for i in (0, 1))
    real = (
        torch.randn(real_n, AR, device=device),
        torch.randn(real_n, AR, device=device),
        torch.rand(real_n, a_dim, device=device) * 2 - 1,
    )

    def step():
        update((wm, actor, value, target, inverse), opts, start, real, a_dim)

    report(step, args.steps, device, args.phases)


if __name__ == "__main__":
    main()
