"""Delta (sec. 5.1, App. D): a trajectory transformer over state-play sequences, for planning with plays.

A state-play sequence (s_0, play_0, s_1, play_1, ...) is taken every H steps from the converted buffer. Each
state dimension is discretized into equal-count bins (:class:`QuantileDiscretizer`, the trajectory
transformer's discretizer) and the play is one token of its own, so a transition is ``D + 1`` tokens; token ids
are offset per position (dimension d uses ids ``d * bins ..``, plays the last ``num_plays`` ids) and the logits
of a position are restricted to its own ids. The model is a small GPT (:class:`GPT`, nanoGPT's layout:
pre-norm blocks, causal self-attention, learned positions) with a key-value cache, so that imagined futures are
sampled one token at a time for a whole batch of sequences at once (:meth:`Delta.sample_state`,
:meth:`Delta.play_logits`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_playbook.checks import positive, run_checks


@dataclass
class DeltaConfig:
    """Delta's size and discretization. The defaults are sized for a CPU: the paper's model (Tables 7 and 10: 4 layers,
    4 heads; TT's default 128 embedding; ``--preset paper`` of ``recipes/maniskill_plan.py``) costs about 5x more per training
    step and per planning call (``benchmarks/planning_speed.py``)."""

    layers: int = 2
    heads: int = 2
    embed: int = 64
    bins: int = 100
    """bins per state dimension"""
    transitions: int = 8
    """transitions per training sequence, and the most the model attends to (beam search's context of 2 earlier
    transitions + the current state + its horizon of 5)"""
    dropout: float = 0.0
    """dropout on the embeddings, the attention weights and the residual branches, in training only (nanoGPT's)"""
    tie_head: bool = False
    """the output heads read the token embeddings (nanoGPT's weight tying): a bin's logit is the product with that
    bin's own input embedding, so carrying a state dimension's bin forward is one mapping for every bin, not one
    learned per bin (by default each position has its own head, as the trajectory transformer's)"""
    tokens: Literal["state", "latent"] = "state"
    """what a state's tokens discretize: the state itself, or the playbook's state-VAE latent (the official code's:
    fewer tokens per transition; imagined latents are decoded back to states for Psi)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        positive(self, "layers", "heads", "embed", "bins", "transitions")


class QuantileDiscretizer(nn.Module):
    """Equal-count bins per dimension, fitted on data [N, D]; decodes a bin to the mean of its training values."""

    def __init__(self, data: torch.Tensor, bins: int):
        super().__init__()
        data = data.float()
        q = torch.linspace(0, 1, bins + 1)
        edges = torch.quantile(data, q, dim=0).T.contiguous()  # [D, bins + 1]
        self.bins = bins
        self.register_buffer("inner", edges[:, 1:-1].contiguous())  # [D, bins - 1]
        tokens = self._bucket(data)
        sums = torch.zeros(data.shape[1], bins).scatter_add_(1, tokens.T, data.T)
        counts = torch.zeros(data.shape[1], bins).scatter_add_(1, tokens.T, torch.ones_like(data.T))
        mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
        self.register_buffer("centres", torch.where(counts > 0, sums / counts.clamp_min(1), mid))

    def _bucket(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, x.shape[-1]).T.contiguous()  # [D, M]
        return torch.searchsorted(self.inner, flat, right=True).T.reshape(x.shape)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """[..., D] floats -> [..., D] bin indices in 0..bins-1."""
        return self._bucket(x.float())

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """[..., D] bin indices -> [..., D] floats."""
        d = torch.arange(tokens.shape[-1], device=tokens.device).expand_as(tokens)
        return self.centres[d, tokens]


class _Block(nn.Module):
    def __init__(self, embed: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(embed), nn.LayerNorm(embed)
        self.qkv = nn.Linear(embed, 3 * embed)
        self.proj = nn.Linear(embed, embed)
        self.mlp = nn.Sequential(nn.Linear(embed, 4 * embed), nn.GELU(), nn.Linear(4 * embed, embed))
        self.dropout = dropout

    def forward(self, x: torch.Tensor, cache: Optional[tuple] = None) -> tuple[torch.Tensor, tuple]:
        """``cache``: None, or this layer's (keys, values, past, shared) of :class:`KVCache`: the preallocated
        per-sequence buffers (written in place), how many of their positions are filled, and the levels of keys
        and values that groups of sequences share before them."""
        B, T, C = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(C, dim=2)
        shape = lambda t: t.view(B, T, self.heads, C // self.heads).transpose(1, 2)  # noqa: E731
        q, k, v = shape(q), shape(k), shape(v)
        past, shared = 0, ()
        if cache is not None:
            keys, values, past, shared = cache
            keys[:, :, past:past + T], values[:, :, past:past + T] = k, v
            k, v = keys[:, :, :past + T], values[:, :, :past + T]
        if shared:
            y = _attend_shared(q, k, v, shared, past)
        elif past == 0:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0)
        elif T == 1:  # one new query sees everything before it
            y = F.scaled_dot_product_attention(q, k, v)
        else:  # new queries see every cached key and the new keys up to their own position
            mask = torch.ones(T, past + T, dtype=torch.bool, device=x.device).tril(past)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self._drop(self.proj(y.transpose(1, 2).reshape(B, T, C)))
        return x + self._drop(self.mlp(self.ln2(x))), (k, v)

    def _drop(self, x: torch.Tensor) -> torch.Tensor:
        """Residual dropout (nanoGPT's), in training only."""
        return F.dropout(x, self.dropout) if self.training and self.dropout > 0 else x


def _attend_shared(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, shared: list, past: int) -> torch.Tensor:
    """Attention of queries ``q`` [B, h, T, d] over the keys and values of ``shared`` levels, then over the
    sequence's own ``k``, ``v`` [B, h, past + T, d] (causal among the new queries).

    A level is (keys, values) [G, h, P, d] that sequence b reads as group b // (B // G)'s: one batched product per
    group and head over all its sequences' queries, so a level's keys are read once per group rather than once
    per sequence (a search's context, held by every beam; a beam's past, held by all its expansions). Sampling
    only (no dropout): training runs without a cache."""
    B, h, T, d = q.shape
    q = q * d ** -0.5
    scores = []
    for sk, _ in shared:
        G, P = sk.shape[0], sk.shape[2]
        qg = q.view(G, B // G, h, T, d).transpose(1, 2).reshape(G * h, B // G * T, d)
        s = torch.bmm(qg, sk.reshape(G * h, P, d).transpose(1, 2))  # [G * h, B // G * T, P]
        scores.append(s.view(G, h, B // G, T, P).transpose(1, 2).reshape(B, h, T, P))
    own = q @ k.transpose(-1, -2)  # [B, h, T, past + T]
    if T > 1:
        mask = torch.ones(T, past + T, dtype=torch.bool, device=q.device).tril(past)
        own = own.masked_fill(~mask, float("-inf"))
    w = torch.softmax(torch.cat(scores + [own], -1), -1)
    start = sum(sk.shape[2] for sk, _ in shared)
    y = w[..., start:] @ v
    start = 0
    for sk, sv in shared:
        G, P = sk.shape[0], sk.shape[2]
        wg = w[..., start:start + P].reshape(G, B // G, h, T, P).transpose(1, 2).reshape(G * h, B // G * T, P)
        y = y + torch.bmm(wg, sv.reshape(G * h, P, d)).view(G, h, B // G, T, d).transpose(1, 2).reshape(B, h, T, d)
        start += P
    return y


class KVCache:
    """Keys and values of every layer, preallocated for the model's whole block and filled in place, so a sampled
    token costs no copy of the past (concatenating per token made copies the largest cost of a planning call).

    :meth:`expand` continues every sequence ``k`` times without copying it: the positions filled so far become a
    shared level that the ``k`` continuations read together (a level of G groups is held by sequences
    b // (B // G)), and each continuation writes only its own later positions. So a beam search's context and
    current state are kept once for all beams, and a beam's past once for its expansions; :meth:`select` copies
    what pruning keeps of the per-beam levels, and leaves a level of one group shared."""

    share_from = 32
    """the fewest continuations :meth:`expand` shares keys for; fewer get copies (below about 32 sequences the
    per-group products cost more than the copies they save: ``benchmarks/planning_speed.py``)"""

    def __init__(self, keys: list, values: list, length: int, shared: Optional[list] = None):
        self.keys, self.values, self.length = keys, values, length
        self.shared = shared or [[] for _ in keys]
        """per layer, the levels (keys, values) [G, heads, P, head_dim] before every sequence's own positions"""

    @property
    def own(self) -> int:
        """positions filled in the per-sequence buffers (after the shared levels)"""
        return self.length - sum(k.shape[2] for k, _ in self.shared[0])

    @classmethod
    def from_layers(cls, layers: list, block: int) -> "KVCache":
        """A cache of capacity ``block`` holding the per-layer (k, v) [B, heads, T, head_dim] of a first pass."""
        keys, values = [], []
        for k, v in layers:
            B, h, T, d = k.shape
            kb, vb = k.new_empty(B, h, block, d), v.new_empty(B, h, block, d)
            kb[:, :, :T], vb[:, :, :T] = k, v
            keys.append(kb)
            values.append(vb)
        return cls(keys, values, layers[0][0].shape[2])

    def layer(self, i: int) -> tuple:
        return self.keys[i], self.values[i], self.own, self.shared[i]

    def select(self, index: torch.Tensor) -> "KVCache":
        """The cache of the sequences ``index``: a level of one group stays shared; the others and the sequences'
        own filled positions are copied into new per-sequence buffers (only filled positions are copied)."""
        B, own = len(self.keys[0]), self.own
        keys, values, shared = [], [], []
        for buf_k, buf_v, levels in zip(self.keys, self.values, self.shared):
            kept = [lv for lv in levels if lv[0].shape[0] == 1]
            parts = [(lk[index // (B // lk.shape[0])], lv[index // (B // lk.shape[0])])
                     for lk, lv in levels if lk.shape[0] > 1] + [(buf_k[index, :, :own], buf_v[index, :, :own])]
            filled = sum(pk.shape[2] for pk, _ in parts)
            capacity = filled + buf_k.shape[2] - own
            out_k = buf_k.new_empty(len(index), buf_k.shape[1], capacity, buf_k.shape[3])
            out_v = torch.empty_like(out_k)
            at = 0
            for pk, pv in parts:
                out_k[:, :, at:at + pk.shape[2]], out_v[:, :, at:at + pk.shape[2]] = pk, pv
                at += pk.shape[2]
            keys.append(out_k)
            values.append(out_v)
            shared.append(kept)
        return KVCache(keys, values, self.length, shared)

    def expand(self, k: int) -> "KVCache":
        """``k`` continuations of every sequence (sequence b's at b * k, ..., b * k + k - 1) that share its filled
        positions as a level and get empty buffers for the rest of the block (copies of it, below
        :attr:`share_from` continuations)."""
        B, own = len(self.keys[0]), self.own
        if B * k < self.share_from:
            return self.select(torch.arange(B, device=self.keys[0].device).repeat_interleave(k))
        keys, values, shared = [], [], []
        for buf_k, buf_v, levels in zip(self.keys, self.values, self.shared):
            rest = lambda buf: buf.new_empty(B * k, buf.shape[1], buf.shape[2] - own, buf.shape[3])  # noqa: E731
            keys.append(rest(buf_k))
            values.append(rest(buf_v))
            shared.append(levels + ([(buf_k[:, :, :own], buf_v[:, :, :own])] if own else []))
        return KVCache(keys, values, self.length, shared)

    def __len__(self) -> int:
        return self.length


class GPT(nn.Module):
    """A causal transformer over token ids, with an optional key-value cache (a list of per-layer (k, v)).

    The output at position t predicts the token at t + 1; with ``stride`` positions per transition, position t
    has its own head (``heads[(t + 1) % stride]``, as the trajectory transformer's per-dimension heads) over the
    ``width`` ids its next token may take, so no output is spent on the ids of other positions.
    """

    def __init__(self, vocab: int, block: int, cfg: DeltaConfig, stride: int = 1, width: Optional[int] = None,
                 head_ids: Optional[torch.Tensor] = None):
        """``head_ids`` [stride, width]: with ``cfg.tie_head``, the global id of each position's local outputs (its
        entries past a position's own count are masked by the caller and may hold any id)."""
        super().__init__()
        self.block, self.stride, self.dropout = block, stride, cfg.dropout
        width = width or vocab
        self.tok = nn.Embedding(vocab, cfg.embed)
        self.pos = nn.Embedding(block, cfg.embed)
        self.blocks = nn.ModuleList(_Block(cfg.embed, cfg.heads, cfg.dropout) for _ in range(cfg.layers))
        self.ln = nn.LayerNorm(cfg.embed)
        if cfg.tie_head:
            if head_ids is None:
                if stride > 1:
                    raise ValueError("GPT: a tied head over several positions per transition needs head_ids")
                head_ids = torch.arange(width)[None]
            if head_ids.shape != (stride, width) or not bool(((head_ids >= 0) & (head_ids < vocab)).all()):
                raise ValueError(f"GPT: head_ids must be [{stride}, {width}] ids below {vocab}")
            self.head = None
            self.register_buffer("head_ids", head_ids.clone())
        else:
            self.head = nn.Parameter(torch.randn(stride, cfg.embed, width) * 0.02)
        self.apply(self._init)

    @staticmethod
    def _init(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, idx: torch.Tensor, cache: Optional[KVCache] = None, keep_cache: bool = True
                ) -> tuple[torch.Tensor, Optional[KVCache]]:
        """Logits [B, T, width] of the tokens ``idx`` [B, T] that follow ``cache``'s; the cache extended by them
        (a new one when ``cache`` is None; None when ``keep_cache`` is False, as in training)."""
        past = 0 if cache is None else len(cache)
        T = idx.shape[1]
        if past + T > self.block:
            raise ValueError(f"sequence of {past + T} tokens exceeds the model's block of {self.block}")
        x = self.tok(idx) + self.pos(torch.arange(past, past + T, device=idx.device))
        if self.training and self.dropout > 0:
            x = F.dropout(x, self.dropout)
        layers = []
        for i, blk in enumerate(self.blocks):
            x, kv = blk(x, None if cache is None else cache.layer(i))
            layers.append(kv)
        slot = (torch.arange(past, past + T, device=idx.device) + 1) % self.stride
        if self.head is None:  # tied: each output is the embedding of the token it stands for
            logits = torch.einsum("btc,twc->btw", self.ln(x), self.tok.weight[self.head_ids[slot]])
        else:
            logits = torch.einsum("btc,tcw->btw", self.ln(x), self.head[slot])  # [T, C, width] heads
        if cache is not None:
            cache.length += T
        elif keep_cache:
            cache = KVCache.from_layers(layers, self.block)
        return logits, cache


def sample_categorical(probs: torch.Tensor, generator=None) -> torch.Tensor:
    """One index per row of ``probs`` [B, V] by inverting the cumulative distribution: the same law as
    ``torch.multinomial(probs, 1)``, about 4x faster on the CPU for beam search's [128, 100] rows (multinomial
    draws an exponential per entry). ``u`` lies in (0, total], so an entry of probability 0 is never drawn (on a
    GPU, whose parallel cumsum need not be monotone, such a draw falls back to the likeliest entry)."""
    cdf = probs.cumsum(-1)
    total = cdf[:, -1:]
    if not bool(total.min() > 0):  # False for a NaN too
        raise ValueError("sample_categorical: a row of probabilities sums to 0 or is not finite")
    u = (1 - torch.rand(len(probs), 1, generator=generator, device=probs.device)) * total
    idx = torch.searchsorted(cdf, u)[:, 0].clamp_max(probs.shape[-1] - 1)
    if probs.is_cuda:
        idx = torch.where(probs.gather(1, idx[:, None])[:, 0] > 0, idx, probs.argmax(-1))
    return idx


def root_copies(logits: torch.Tensor, cache, roots: int):
    """A search's ``roots`` starting copies of one sequence's ``logits`` [1, V] and ``cache`` (beam searches start
    from ``width`` of them, as the trajectory transformer's ``beam_plan``); the copies share the cache's keys."""
    if roots == 1:
        return logits, cache
    return logits[torch.zeros(roots, dtype=torch.long, device=logits.device)], expand_cache(cache, roots)


def expand_cache(cache, k: int):
    """The cache of ``k`` continuations of every sequence, sequence b's at b * k, ..., b * k + k - 1 (beam
    expansion): a :class:`KVCache` shares the sequences' keys with their continuations (:meth:`KVCache.expand`);
    any list of per-layer tensors indexed by sequence first is repeated."""
    if isinstance(cache, KVCache):
        return cache.expand(k)
    return reorder_cache(cache, torch.arange(len(cache[0][0])).repeat_interleave(k))


def reorder_cache(cache, index: torch.Tensor):
    """The cache of the sequences ``index`` (beam pruning and expansion): a :class:`KVCache`, or any list of
    per-layer tensors indexed by sequence first."""
    if isinstance(cache, KVCache):
        return cache.select(index)
    return [(k[index], v[index]) for k, v in cache]


class LatentCodec(nn.Module):
    """States <-> a playbook's state-VAE latents (the encoder's mean of the normalized state; the decoder's output,
    un-normalized), for a Delta over latents (``DeltaConfig.tokens = "latent"``). Frozen: Delta does not train it."""

    def __init__(self, normalizer: nn.Module, vae: nn.Module):
        super().__init__()
        self.normalizer, self.vae = normalizer, vae
        self.state_dim = normalizer.loc.shape[0]
        for p in self.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def encode(self, states: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(self.normalizer(states), sample=False)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.vae.decoder(latents) * self.normalizer.scale + self.normalizer.loc


class Delta(nn.Module):
    """Delta: the discretizer and the GPT over (state tokens, play token) transitions.

    ``obs_dim`` is the number of tokens per state and ``state_dim`` the states' size: equal, unless a ``codec``
    (:class:`LatentCodec`) turns states into latents before they are discretized."""

    def __init__(self, discretizer: QuantileDiscretizer, num_plays: int, cfg: Optional[DeltaConfig] = None,
                 codec: Optional[LatentCodec] = None, *, allowed: Optional[torch.Tensor] = None):
        """``allowed`` [stride, width]: the local ids each position of a transition takes (position ``d``'s ids
        start at ``d * bins``). Default: the state's positions take a bin each, the last one a play."""
        super().__init__()
        cfg = cfg or DeltaConfig()
        self.cfg, self.discretizer, self.num_plays, self.codec = cfg, discretizer, num_plays, codec
        self.obs_dim = discretizer.inner.shape[0]
        self.state_dim = codec.state_dim if codec is not None else self.obs_dim
        if allowed is None:
            allowed = torch.zeros(self.obs_dim + 1, max(cfg.bins, num_plays), dtype=torch.bool)
            allowed[: self.obs_dim, : cfg.bins] = True
            allowed[self.obs_dim, :num_plays] = True
        self.stride, self.width = allowed.shape  # tokens per transition; the heads' local outputs
        self.vocab = int(allowed.sum())
        offset = torch.arange(self.stride) * cfg.bins  # local -> global id
        head_ids = offset[:, None] + torch.arange(self.width)
        if int(head_ids[allowed].max()) >= self.vocab:
            raise ValueError(f"Delta: allowed {tuple(allowed.shape)} does not fit the id layout d * bins + local "
                             f"of a vocabulary of {self.vocab}")
        head_ids = head_ids.clamp_max(self.vocab - 1)  # past a position's count: masked, any id will do
        self.gpt = GPT(self.vocab, cfg.transitions * self.stride, cfg, self.stride, self.width, head_ids)
        # the heads' outputs are local (bin b or play p) and masked past a position's own count
        self.register_buffer("allowed", allowed)
        self.register_buffer("offset", offset)

    @classmethod
    def fit(cls, states: torch.Tensor, num_plays: int, cfg: Optional[DeltaConfig] = None,
            codec: Optional[LatentCodec] = None) -> "Delta":
        """The discretizer fitted on ``states`` [N, state_dim] (on their latents, with a ``codec``)."""
        cfg = cfg or DeltaConfig()
        data = states if codec is None else codec.encode(states.float())
        return cls(QuantileDiscretizer(data, cfg.bins), num_plays, cfg, codec)

    # -- tokens ---------------------------------------------------------------------------------------------
    def state_tokens(self, states: torch.Tensor) -> torch.Tensor:
        """[..., state_dim] -> [..., obs_dim] token ids."""
        if self.codec is not None:
            states = self.codec.encode(states.float())
        offsets = torch.arange(self.obs_dim, device=states.device) * self.cfg.bins
        return self.discretizer.encode(states) + offsets

    def play_token(self, play: torch.Tensor) -> torch.Tensor:
        return play.long() + self.obs_dim * self.cfg.bins

    def decode_state(self, tokens: torch.Tensor) -> torch.Tensor:
        """[..., obs_dim] token ids -> [..., state_dim] states."""
        offsets = torch.arange(self.obs_dim, device=tokens.device) * self.cfg.bins
        values = self.discretizer.decode(tokens - offsets)
        return values if self.codec is None else self.codec.decode(values)

    def sequence_tokens(self, states: torch.Tensor, plays: torch.Tensor) -> torch.Tensor:
        """[B, L, D] states, [B, L] plays -> [B, L * (D + 1)] ids."""
        tok = torch.cat([self.state_tokens(states), self.play_token(plays).unsqueeze(-1)], -1)
        return tok.reshape(tok.shape[0], -1)

    def _masked(self, logits: torch.Tensor, start: int) -> torch.Tensor:
        """Local logits (bins or plays) predicting positions start, start + 1, ..., past each position's count
        masked."""
        pos = (torch.arange(logits.shape[1], device=logits.device) + start) % self.stride
        return logits.masked_fill(~self.allowed[pos], float("-inf"))

    def to_global(self, local: torch.Tensor, position: int) -> torch.Tensor:
        """A sampled local id (bin or play) at ``position`` -> its token id."""
        return local + self.offset[position % self.stride]

    # -- training -------------------------------------------------------------------------------------------
    def _next_token_logits(self, states: torch.Tensor, plays: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits [B, T - 1, width] of every token after the first, and its target within its slot's vocabulary."""
        tok = self.sequence_tokens(states, plays)
        logits, _ = self.gpt(tok[:, :-1], keep_cache=False)
        pos = torch.arange(1, tok.shape[1], device=tok.device) % self.stride
        return self._masked(logits, 1), tok[:, 1:] - self.offset[pos]

    def _real_targets(self, state_real: Optional[torch.Tensor], play_real: Optional[torch.Tensor], caller: str
                      ) -> Optional[torch.Tensor]:
        """[B, L] state and play masks -> [B, T - 1]: which next-token targets are data (None without masks)."""
        if (state_real is None) != (play_real is None):
            raise ValueError(f"Delta.{caller}: give both state_real and play_real, or neither")
        if state_real is None:
            return None
        real = torch.cat([state_real.unsqueeze(-1).expand(-1, -1, self.stride - 1), play_real.unsqueeze(-1)], -1)
        return real.reshape(real.shape[0], -1)[:, 1:]

    def loss(self, states: torch.Tensor, plays: torch.Tensor, state_real: Optional[torch.Tensor] = None,
             play_real: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Next-token cross-entropy of the sequences ([B, L, D], [B, L]).

        ``state_real``, ``play_real`` ([B, L] bool, both or neither): which states and plays are data, the others
        padding (:func:`~torchrl_playbook.data.state_play.padded_sequences`); the mean is then over the real
        tokens only. Padding must come after the real tokens of its sequence (causal attention)."""
        real = self._real_targets(state_real, play_real, "loss")
        logits, target = self._next_token_logits(states, plays)
        if real is None:
            return F.cross_entropy(logits.reshape(-1, self.width), target.reshape(-1))
        ce = F.cross_entropy(logits.reshape(-1, self.width), target.reshape(-1), reduction="none")
        return ce[real.reshape(-1)].mean()

    @torch.no_grad()
    def token_nll(self, states: torch.Tensor, plays: torch.Tensor, state_real: Optional[torch.Tensor] = None,
                  play_real: Optional[torch.Tensor] = None) -> dict[str, torch.Tensor]:
        """The per-token terms of :meth:`loss`, split by kind: ``{"state": nll, "play": nll}``, each the 1-D
        tensor of the next-token NLL (nats) of every real target of that kind (all of them without masks), and
        ``"state_dim"``: the state dimension (token slot) of each ``"state"`` entry."""
        real = self._real_targets(state_real, play_real, "token_nll")
        logits, target = self._next_token_logits(states, plays)
        ce = F.cross_entropy(logits.transpose(1, 2), target, reduction="none")  # [B, T - 1]
        real = torch.ones_like(ce, dtype=torch.bool) if real is None else real
        slot = (torch.arange(1, ce.shape[1] + 1, device=ce.device) % self.stride).expand_as(ce)
        is_play = slot == self.stride - 1
        return {"state": ce[real & ~is_play], "play": ce[real & is_play], "state_dim": slot[real & ~is_play]}

    # -- sampling -------------------------------------------------------------------------------------------
    @torch.no_grad()
    def start(self, tokens: torch.Tensor) -> tuple[torch.Tensor, KVCache]:
        """Run a prefix [B, T] that ends with a state's tokens; returns the logits over the plays of the next token
        ([B, width], past ``num_plays`` masked) and the cache."""
        logits, cache = self.gpt(tokens)
        return self._masked(logits[:, -1:], tokens.shape[1])[:, 0], cache

    @torch.no_grad()
    def step(self, token: torch.Tensor, cache: KVCache, position: int) -> tuple[torch.Tensor, KVCache]:
        """Feed one token [B] at sequence ``position``; the logits of the token after it, and the cache."""
        logits, cache = self.gpt(token[:, None], cache)
        return self._masked(logits, position + 1)[:, 0], cache

    @torch.no_grad()
    def sample_tokens(self, logits: torch.Tensor, cache: KVCache, position: int, count: int, generator=None,
                      likeliest: bool = False) -> tuple[torch.Tensor, torch.Tensor, KVCache]:
        """Sample ``count`` tokens one after the other, the first from ``logits`` (the logits of ``position``);
        returns their ids [B, count], the logits of the token after them and the cache. ``likeliest``: each token
        the likeliest given those before it (the trajectory transformer's ``k_obs`` 1), drawing no random number."""
        out = []
        for d in range(count):
            local = logits.argmax(-1) if likeliest else sample_categorical(torch.softmax(logits, -1), generator)
            tok = self.to_global(local, position + d)
            out.append(tok)
            logits, cache = self.step(tok, cache, position + d)
        return torch.stack(out, -1), logits, cache

    @torch.no_grad()
    def sample_state(self, logits: torch.Tensor, cache: KVCache, position: int, generator=None,
                     likeliest: bool = False) -> tuple[torch.Tensor, torch.Tensor, KVCache]:
        """Sample the D tokens of the next state, starting from ``logits`` (those after a play token at
        ``position - 1``); returns the state's token ids [B, D], the logits of the play after it and the cache.
        ``likeliest`` as in :meth:`sample_tokens`."""
        return self.sample_tokens(logits, cache, position, self.obs_dim, generator, likeliest)

    def max_transitions(self) -> int:
        return self.cfg.transitions

