"""MAPPO (Yu et al. 2022) with parameter sharing and a centralized critic (CTDE).

``MAPPOLearner.update(rollout)`` reads top to bottom like CleanRL's ppo.py: values of the
whole rollout in one critic pass, GAE, flatten, epochs x shuffled minibatches of the clipped
surrogate + value loss - entropy bonus, gradient clipping, and the target-KL guard of the
thesis (Listing 5) on CleanRL's k3 estimator ``(ratio - 1) - log ratio`` (``kl_estimator: k1``:
Listing 5's ``-log ratio``): with ``kl_guard: minibatch`` the first minibatch whose estimate
exceeds ``target_kl`` is not applied and the update ends there (Listing 5's ``break``); with
``epoch_mean`` the remaining epochs are skipped once an epoch's mean estimate exceeds it. Either way the update counts one early stop. Paused
transitions (mask False) stay in the batch with weight 0 (every loss term and statistic is a
mean over the real ones), so every update has the same tensor shapes (see :func:`minibatch_size`).
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import torch
from torch import nn

from dagcraft.config import ADAM_IMPLS, KL_ESTIMATORS, KL_GUARDS, PPOConfig
from dagcraft.layout import N_ACTIONS, obs_from_state
from dagcraft.nets import Actor, Critic, fused_available, fused_mlp
from dagcraft.rollout import Rollout
from dagcraft.services.learner.gae import gae
from dagcraft.world import WorldSpec

# oneDNN and PyTorch's ideep layer keep one cached kernel per matmul shape (1,024 entries each by
# default, several hundred KiB apiece with bf16): bound both unless the user set them. Read
# lazily at the first matmul, so setting them here (before any update) takes effect.
for _var in ("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "LRU_CACHE_CAPACITY"):
    os.environ.setdefault(_var, "256")


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (else autocast would be slower)."""
    cpu = torch.cpu
    return bool(getattr(cpu, "_is_avx512_bf16_supported", lambda: False)()) or bool(
        getattr(cpu, "_is_amx_tile_supported", lambda: False)()
    )


def minibatch_size(size: int, num_minibatches: int) -> int:
    """``size // num_minibatches`` (at least 1): CleanRL's minibatch, the remainder left out.

    ``size`` is the rollout's whole ``T x N``, paused transitions included (they are masked in
    the loss, not dropped), so the minibatch shape is the same every update. Why it matters:
    with bf16 autocast, oneDNN builds and caches kernels per matmul shape, and when the size
    followed the count of unpaused transitions (a new shape nearly every update in services
    mode) the learner's native memory grew 4-7 MiB per update, then churned in the bounded
    caches (docs/reliability.md).
    """
    return max(1, size // num_minibatches)


def compiled(fn):
    """``torch.compile(fn)`` for ``ppo.compile`` (static shapes: the minibatch's shape is the
    same every update). TorchInductor writes and builds C++ for the CPU, so it needs a C++
    compiler at run time: without one this is a ValueError naming the setting, not a crash at
    the first update."""
    cxx = os.environ.get("CXX", "g++")
    if shutil.which(cxx) is None:
        raise ValueError(f"ppo.compile: true needs a C++ compiler at run time ({cxx!r} is not on "
                         "PATH; set CXX, install g++, or leave ppo.compile false)")  # fmt: skip
    return torch.compile(fn, dynamic=False)


def _wmean(x: torch.Tensor, w: torch.Tensor | None, count: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``x`` (rows first) over the rows whose weight ``w`` is 1 (``count`` of them);
    the plain mean when nothing is paused (``w`` None), so such runs are bit for bit as before."""
    if w is None:
        return x.mean()
    per_row = x[0].numel()
    return (x * w.view(-1, *([1] * (x.dim() - 1)))).sum() / (count * per_row)


def flatten(params: list[nn.Parameter]) -> torch.Tensor:
    """One fp32 buffer holding every parameter's data and one holding their gradients: each
    parameter becomes a view into the first, its ``.grad`` a view into the second (autograd
    accumulates into an existing ``.grad`` in place). Returns the flat leaf the optimizer steps,
    whose ``.grad`` is the flat gradient; the parameters keep their values."""
    total = sum(p.numel() for p in params)
    data, grad = torch.empty(total), torch.zeros(total)
    o = 0
    for p in params:
        k = p.numel()
        data[o : o + k].copy_(p.detach().reshape(-1))
        p.data = data[o : o + k].view_as(p)
        p.grad = grad[o : o + k].view_as(p)
        o += k
    flat = nn.Parameter(data)
    flat.grad = grad
    return flat


def adam_state_for(saved: dict, params: list[nn.Parameter], *, flat: bool) -> dict:
    """A saved Adam state in the layout this learner's optimizer has: per parameter tensor, or
    one flat tensor (``ppo.fused``). A checkpoint of either layout resumes in the other."""
    saved_flat = len(saved["param_groups"][0]["params"]) == 1 and len(params) > 1
    if saved_flat == flat or not saved["state"]:
        return saved
    groups = [{**saved["param_groups"][0], "params": [0] if flat else list(range(len(params)))}]
    if flat:  # per tensor -> flat (the same step count for every tensor)
        per = [saved["state"][i] for i in range(len(params))]
        state = {0: {"step": per[0]["step"],
                     **{k: torch.cat([s[k].reshape(-1) for s in per])
                        for k in ("exp_avg", "exp_avg_sq")}}}  # fmt: skip
    else:  # flat -> per tensor
        one, state, o = saved["state"][0], {}, 0
        for i, p in enumerate(params):
            k = p.numel()
            state[i] = {"step": one["step"].clone(),
                        **{n: one[n][o : o + k].view_as(p).clone()
                           for n in ("exp_avg", "exp_avg_sq")}}  # fmt: skip
            o += k
    return {"state": state, "param_groups": groups}


class MAPPOLearner:
    def __init__(self, spec: WorldSpec, ppo: PPOConfig, *, obs_mode: str = "hrl", seed: int = 0):
        if ppo.kl_guard not in KL_GUARDS:
            raise ValueError(
                f"ppo.kl_guard must be one of {', '.join(KL_GUARDS)}, got {ppo.kl_guard!r}"
            )
        if ppo.kl_estimator not in KL_ESTIMATORS:
            raise ValueError(f"ppo.kl_estimator must be one of {', '.join(KL_ESTIMATORS)}, "
                             f"got {ppo.kl_estimator!r}")  # fmt: skip
        if ppo.adam not in ADAM_IMPLS:
            raise ValueError(f"ppo.adam must be one of {', '.join(ADAM_IMPLS)}, got {ppo.adam!r}")
        self.spec, self.cfg, self.obs_mode = spec, ppo, obs_mode
        torch.manual_seed(seed)
        self.n_opt = len(spec.options)
        obs_dim = spec.obs_dim_hrl if obs_mode == "hrl" else spec.obs_dim_mixing
        self.actor = Actor(obs_dim, N_ACTIONS, ppo.actor_hidden, ppo.activation)
        critic_in = spec.state_dim + spec.n_agents * self.n_opt
        self.critic = Critic(critic_in, spec.n_agents, ppo.critic_hidden, ppo.activation)
        self.params = [*self.actor.parameters(), *self.critic.parameters()]
        # ppo.fused: every parameter (and gradient) a view into one flat buffer, so Adam and the
        # clip run a handful of ops on one tensor instead of on 12 (the same elementwise Adam)
        self._flat = flatten(self.params) if ppo.fused else None
        impl = {"for_loop": {"foreach": False}, "foreach": {"foreach": True},
                "fused": {"fused": True}}[ppo.adam]  # fmt: skip
        self.optimizer = torch.optim.Adam(
            [self._flat] if ppo.fused else self.params, lr=ppo.lr, eps=1e-5, **impl
        )
        self._clip_foreach = ppo.adam != "for_loop"
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.version = 0  # policy version: +1 per update
        self.updates = 0
        self.kl_early_stops = 0
        self._eye = np.eye(self.n_opt, dtype=np.float32)
        self.bf16 = ppo.bf16 == "on" or (ppo.bf16 == "auto" and native_bf16())
        if ppo.fused and ppo.compile:
            raise ValueError("ppo.fused and ppo.compile exclude each other (choose one)")
        if ppo.fused and not fused_available():
            raise ValueError("ppo.fused: true needs a torch built with MKLDNN (oneDNN)")
        self._compiled_loss = compiled(self._minibatch_loss) if ppo.compile else None

    def __getstate__(self) -> dict:
        # a compiled function is bound to this learner's modules: a copy (deepcopy, pickle)
        # compiles its own (TorchInductor's cache makes that seconds, not a minute)
        state = self.__dict__.copy()
        state["_compiled_loss"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._flat is not None:  # a copied Parameter is a clone: share one buffer again
            old, self._flat = self._flat, flatten(self.params)
            self.optimizer.param_groups[0]["params"] = [self._flat]
            if old in self.optimizer.state:
                self.optimizer.state[self._flat] = self.optimizer.state.pop(old)
        if self.cfg.compile:
            self._compiled_loss = compiled(self._minibatch_loss)

    def _loss_fn(self, *args):
        return (self._compiled_loss or self._minibatch_loss)(*args)

    @staticmethod
    def _autocast(enabled: bool):
        """bfloat16 matmuls (fp32 weights and accumulation) on CPUs with native bf16."""
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)

    def critic_input(self, state: np.ndarray, options: np.ndarray) -> np.ndarray:
        """[s || e_o(agent 0) || e_o(agent 1) ...] (eq. 33)."""
        onehots = self._eye[options].reshape(*options.shape[:-1], -1)
        return np.concatenate([state, onehots], axis=-1)

    def update(self, ro: Rollout) -> dict:
        cfg, start = self.cfg, time.perf_counter()
        t_len, n, a = ro.actions.shape
        crit_in = torch.from_numpy(self.critic_input(ro.state, ro.options))  # (T+1, N, Sx)
        with torch.no_grad():  # fused: in fp32 too (GAE's values), one oneDNN call a layer
            values = (fused_mlp(self.critic.net, crit_in, cfg.activation, bf16=False)
                      if cfg.fused else self.critic(crit_in)).numpy()  # (T+1, N, A)  # fmt: skip
        dones, masks = ro.dones[..., None], ro.masks[..., None]
        adv, ret = gae(ro.rewards, values, dones, cfg.gamma, cfg.gae_lambda, masks)
        # TD errors of the critic (thesis 5.3.2 / Table 9), per agent, over real transitions
        td = ro.rewards + cfg.gamma * values[1:] * (1.0 - dones) - values[:-1]
        real = ro.masks.reshape(-1)
        td_real = td.reshape(-1, a)[real]

        # The whole T x N batch, paused transitions too (weight 0): the same shapes every update
        obs = obs_from_state(self.spec, ro.state[:t_len], ro.options[:t_len], self.obs_mode)
        b_obs = torch.from_numpy(obs.reshape(-1, a, obs.shape[-1]))
        b_act = torch.from_numpy(ro.actions.reshape(-1, a).astype(np.int64))
        b_logp = torch.from_numpy(ro.logp.reshape(-1, a))
        b_adv = torch.from_numpy(adv.reshape(-1, a))
        b_ret = torch.from_numpy(ret.reshape(-1, a))
        b_val = torch.from_numpy(values[:-1].reshape(-1, a))
        b_crit = crit_in[:-1].reshape(t_len * n, -1)
        batch = [b_obs, b_act, b_logp, b_adv, b_ret, b_val, b_crit]
        paused = not real.all()
        if paused:
            batch.append(torch.from_numpy(real.astype(np.float32)))
        # One gather a minibatch, not one per tensor: every row's data packed side by side in
        # one fp32 matrix (the actions are small ints, exact in fp32), split after the gather.
        packed = torch.cat([t.reshape(t_len * n, -1).float() for t in batch], dim=1)
        widths = [t[0].numel() for t in batch]
        size = t_len * n
        mb_size = minibatch_size(size, cfg.num_minibatches)

        kls, clipfracs, early_stop, epochs_run = [], [], False, 0
        per_minibatch = cfg.target_kl is not None and cfg.kl_guard == "minibatch"
        pg_l = v_l = ent = torch.zeros(())
        for _epoch in range(cfg.num_epochs):
            perm = torch.randperm(size, generator=self.gen)
            epoch_kls = []
            for lo in range(0, size - mb_size + 1, mb_size):
                mb = perm[lo : lo + mb_size]
                # index_select, not t[mb]: ~4x faster gathers of rows on CPU (docs/benchmarks.md)
                parts = packed.index_select(0, mb).split(widths, dim=1)
                m_obs, m_act, m_logp, m_adv, m_ret, m_val, m_crit, *m_w = (
                    p.reshape(mb_size, *t.shape[1:]).to(t.dtype).contiguous()
                    for p, t in zip(parts, batch, strict=True)
                )
                m_w = m_w[0] if paused else None
                count = m_w.sum() if paused else None
                if paused and not count:
                    continue  # every transition of this minibatch was paused: no step
                loss, mb_pg, mb_v, mb_ent, ratio, logratio = self._loss_fn(
                    m_obs, m_act, m_logp, m_adv, m_ret, m_val, m_crit, m_w, count
                )
                with torch.no_grad():
                    epoch_kls.append(self._approx_kl(ratio, logratio, m_w, count, cfg.kl_estimator))
                    clipped = ((ratio - 1.0).abs() > cfg.clip_eps).float()
                    clipfracs.append(_wmean(clipped, m_w, count).item())
                if per_minibatch and epoch_kls[-1] > cfg.target_kl:
                    early_stop = True  # Listing 5: this minibatch's step is not taken
                    break
                pg_l, v_l, ent = mb_pg, mb_v, mb_ent  # the losses of the last step taken
                if self._flat is None:
                    self.optimizer.zero_grad(set_to_none=True)
                else:  # the gradients accumulate into the flat buffer's views
                    self._flat.grad.zero_()
                loss.backward()
                self._clip_and_step()
            kls.extend(epoch_kls)
            epochs_run += 1  # an epoch the minibatch guard ended counts as run
            if early_stop:
                break
            guard = cfg.target_kl is not None and not per_minibatch
            if guard and float(np.mean(epoch_kls)) > cfg.target_kl:
                early_stop = True
                break
        self.kl_early_stops += early_stop
        self.updates += 1
        self.version += 1
        r_ret, r_val = b_ret.numpy()[real], b_val.numpy()[real]
        var_y = float(np.var(r_ret)) if len(r_ret) else 0.0
        explained = float("nan") if var_y == 0 else 1.0 - float(np.var(r_ret - r_val)) / var_y
        return {
            "update": self.updates,
            "policy_version": self.version,
            "policy_loss": float(pg_l.detach()),
            "value_loss": float(v_l.detach()),
            "entropy": float(ent.detach()),
            "approx_kl_mean": float(np.mean(kls)) if kls else 0.0,
            "approx_kl_max": float(np.max(kls)) if kls else 0.0,
            "clipfrac": float(np.mean(clipfracs)) if clipfracs else 0.0,
            "early_stop": early_stop,
            "epochs_run": epochs_run,
            "kl_early_stops_total": self.kl_early_stops,
            "explained_variance": explained,
            "td_error_mean": [float(x) for x in td_real.mean(axis=0)]
            if len(td_real)
            else [0.0] * a,
            "td_error_var": [float(x) for x in td_real.var(axis=0)] if len(td_real) else [0.0] * a,
            "update_seconds": time.perf_counter() - start,
            "samples": int(real.sum()),
        }

    def _minibatch_loss(self, m_obs, m_act, m_logp, m_adv, m_ret, m_val, m_crit, m_w, count):
        """One minibatch's clipped surrogate + value loss - entropy bonus (eq. 29-31; CleanRL's
        order of terms), with the policy ratio and its log for the KL guard and the clip
        fraction. Tensors only, no host sync: ``ppo.compile`` hands the whole function,
        forward and backward, to ``torch.compile``. ``m_w``/``count``: the real transitions'
        weights and count, None when nothing in the rollout is paused."""
        cfg, a = self.cfg, m_adv.shape[-1]
        paused = m_w is not None
        new_logp, ent_rows = self._policy(m_obs, m_act)  # (m, A) each
        logratio = new_logp - m_logp
        ratio = logratio.exp()
        mb_adv = m_adv
        if cfg.norm_adv and not paused:
            mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
        elif cfg.norm_adv:  # mean and unbiased std over the real transitions
            mu = _wmean(mb_adv, m_w, count)
            dev2 = (mb_adv - mu) ** 2 * m_w[:, None]
            std = (dev2.sum() / (count * a - 1).clamp(min=1)).sqrt()
            mb_adv = (mb_adv - mu) / (std + 1e-8)
        pg_l = _wmean(torch.max(
            -mb_adv * ratio, -mb_adv * ratio.clamp(1 - cfg.clip_eps, 1 + cfg.clip_eps)
        ), m_w, count)  # fmt: skip
        ent = _wmean(ent_rows, m_w, count)
        v = self._forward(self.critic, m_crit)
        if cfg.clip_vloss:
            v_clip = m_val + (v - m_val).clamp(-cfg.clip_eps, cfg.clip_eps)
            v_l = 0.5 * _wmean(torch.max((v - m_ret) ** 2, (v_clip - m_ret) ** 2), m_w, count)
        else:
            v_l = 0.5 * _wmean((v - m_ret) ** 2, m_w, count)
        loss = pg_l - cfg.ent_coef * ent + cfg.vf_coef * v_l
        return loss, pg_l, v_l, ent, ratio, logratio

    @torch.no_grad()
    def _clip_and_step(self) -> None:
        """``clip_grad_norm_`` then ``Adam.step``, written out for torch's for-loop Adam (the
        default): the same arithmetic as torch's (non-foreach clip, non-capturable Adam, the
        state in ``self.optimizer``, so checkpoints are unchanged; tested bit for bit), without
        the ~0.4-1 ms of Python a minibatch those two calls cost at these sizes. With
        ``ppo.fused`` the one tensor is the flat buffer. ``ppo.adam`` foreach/fused call
        torch's."""
        cfg = self.cfg
        params = self.optimizer.param_groups[0]["params"]
        if cfg.adam != "for_loop":
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=self._clip_foreach)
            self.optimizer.step()
            return
        grads = [p.grad for p in params]
        norms = [torch.linalg.vector_norm(g, 2.0) for g in grads]
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        coef = torch.clamp(cfg.max_grad_norm / (total + 1e-6), max=1.0)
        for g in grads:
            g.mul_(coef)
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        lr, eps = group["lr"], group["eps"]
        for p, grad in zip(params, grads, strict=True):
            state = self.optimizer.state[p]
            if not state:  # torch's lazy initialization, as Adam._init_group does it
                state["step"] = torch.tensor(0.0)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            step_t, exp_avg, exp_avg_sq = state["step"], state["exp_avg"], state["exp_avg_sq"]
            step_t += 1
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = step_t.item()
            step_size = lr / (1 - beta1**step)
            bias_correction2_sqrt = (1 - beta2**step) ** 0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
            p.addcdiv_(exp_avg, denom, value=-step_size)

    def _policy(self, m_obs: torch.Tensor, m_act: torch.Tensor):
        """The taken actions' log-probabilities and the policy's entropy, per (row, agent).
        Fused, the logits come as (actions, rows): the softmax's reductions then run across
        rows instead of along a contiguous dim of 5 (~15x faster on CPU, docs/benchmarks.md)."""
        if self.cfg.fused:
            logp_t = torch.log_softmax(
                fused_mlp(self.actor.net, m_obs, self.cfg.activation, self.bf16, transposed=True),
                dim=0,
            )  # (5, m * A)
            new_logp = logp_t.gather(0, m_act.reshape(1, -1)).view_as(m_act)
            return new_logp, -(logp_t.exp() * logp_t).sum(0).view_as(m_act)
        logp_all = torch.log_softmax(self._forward(self.actor.net, m_obs), dim=-1)  # (m, A, 5)
        new_logp = logp_all.gather(-1, m_act.unsqueeze(-1)).squeeze(-1)
        return new_logp, -(logp_all.exp() * logp_all).sum(-1)

    def _forward(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """A network's minibatch forward, fp32 out: autocast, or the fused MLP (``ppo.fused``;
        ``net`` a layer stack or a module holding one as ``.net``)."""
        if self.cfg.fused:
            return fused_mlp(getattr(net, "net", net), x, self.cfg.activation, self.bf16)
        with self._autocast(self.bf16):
            return net(x).float()

    @staticmethod
    def _approx_kl(ratio: torch.Tensor, logratio: torch.Tensor, w=None, count=None,
                   estimator: str = "k3") -> float:  # fmt: skip
        """An estimate of KL(old || new) over a minibatch's real transitions: CleanRL's k3
        (``(ratio - 1) - log ratio``: >= 0, low variance) or Listing 5's k1 (``-log ratio``)."""
        if estimator == "k1":
            return _wmean(-logratio, w, count).item()
        return _wmean((ratio - 1) - logratio, w, count).item()

    # ---- weights and checkpoints ---------------------------------------------------------------
    def policy_state(self) -> dict:
        return {k: v.detach().clone() for k, v in self.actor.state_dict().items()}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "gen": self.gen.get_state(),
            "version": self.version,
            "updates": self.updates,
            "kl_early_stops": self.kl_early_stops,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])  # copies into the parameters (flat views stay)
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(
            adam_state_for(state["optimizer"], self.params, flat=self._flat is not None)
        )
        self.gen.set_state(state["gen"])
        self.version = state["version"]
        self.updates = state["updates"]
        self.kl_early_stops = state["kl_early_stops"]
