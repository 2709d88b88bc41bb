"""The referring field: frozen Gaussians, a learned feature per Gaussian, small MLPs and one
cross-attention block from Gaussians to words (ReferSplat's design, METHOD.md Stage 3).

For Gaussian g and a text of words ``w_1..w_L`` (padding masked everywhere):

- ``h_g = MLP_gauss(f_g) + MLP_pos(norm(x_g))`` (``width``-d), ``f_g`` the 16-d learned feature,
  ``norm`` maps the scene's bounding box of centres to ``[-1, 1]^3``;
- ``w_j = MLP_text(word_j)`` (``width``-d), from the frozen encoder's word features;
- ``g' = h_g + W_o (sum_j a_gj W_v w_j) + b_o`` with ``a_g = softmax_j(<W_q h_g, W_k w_j> / sqrt(A))``;
- the response ``r_g = sum_j <g', w_j>``, rendered like a colour channel into a logit image.

Because ``r`` is linear in ``g'``, it is computed without materialising ``g'`` for every
(Gaussian, text): with ``s = sum_j w_j`` and ``c_j = <W_o W_v w_j + b_o, s>``,
``r_g = <h_g, s> + sum_j a_gj c_j`` (exactly equal). ``g'`` itself is only formed as the mean
over a query's selected Gaussians (:meth:`ReferringField.query_features`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from trackref3d.field.config import FEATURE_DIM, WIDTH


def mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, d_out))


@dataclass
class Texts:
    """A batch of texts projected into the field's space.

    Attributes:
        words: (T, L, C) ``w_j`` (zero at padding).
        mask: (T, L) bool, False at padding.
        keys: (T, L, A) ``W_k w_j``.
        values: (T, L, C) ``W_o W_v w_j + b_o``.
        total: (T, C) ``s = sum_j w_j`` over the words.
        scores: (T, L) ``c_j = <values_j, s>``.
        embedding: (T, C) the mean of the words: the text's embedding for the contrastive loss.
        lengths: (T,) int64 position of each text's last word plus one.
    """

    words: Tensor
    mask: Tensor
    keys: Tensor
    values: Tensor
    total: Tensor
    scores: Tensor
    embedding: Tensor
    lengths: Tensor

    def __len__(self) -> int:
        return int(self.words.shape[0])


@dataclass
class Responses:
    """Per-Gaussian responses of a set of Gaussians to a batch of texts.

    Attributes:
        r: (n, T) responses (logits per Gaussian).
        h: (n, C) the Gaussians' embeddings ``h_g``.
        q: (n, A) their attention queries ``W_q h_g``.
    """

    r: Tensor
    h: Tensor
    q: Tensor


class _WordAttention(torch.autograd.Function):
    """``sum_l softmax_l(scale <q_n, k_tl> + bias_tl) c_tl`` for (n, A) q, (T, L, A) k, (T, L) c -> (n, T).

    Fused forward and backward: the (n, T, L) attention is the only large tensor kept, and the
    softmax's gradient ``a_l (c_l - r)`` is formed in place.
    """

    @staticmethod
    def forward(ctx, q: Tensor, keys: Tensor, scores: Tensor, bias: Tensor, scale: float) -> Tensor:
        t, length, a_dim = keys.shape
        flat = keys.reshape(t * length, a_dim)
        att = torch.addmm(bias.reshape(1, t * length), q, flat.T, alpha=scale).view(-1, t, length)
        # The softmax by hand, in place: torch's CPU softmax over a short last axis (a text's words)
        # is about 2.5x slower, and this is the step's largest tensor.
        att.sub_(att.amax(dim=-1, keepdim=True)).exp_()
        att.div_(att.sum(dim=-1, keepdim=True))
        r = torch.einsum("ntl,tl->nt", att, scores)
        ctx.save_for_backward(q, flat, scores, att, r)
        ctx.scale = scale
        return r

    @staticmethod
    def backward(ctx, grad: Tensor):
        q, flat, scores, att, r = ctx.saved_tensors
        n, t, length = att.shape
        grad_scores = torch.einsum("nt,ntl->tl", grad, att)
        g = att * grad.unsqueeze(-1)
        g.mul_(scores.unsqueeze(0) - r.unsqueeze(-1))
        g = g.view(n, t * length)
        grad_q = (g @ flat).mul_(ctx.scale)
        grad_keys = (g.T @ q).mul_(ctx.scale).view(t, length, -1)
        return grad_q, grad_keys, grad_scores, None, None


#: Texts per attention bucket: a batch is sorted by length and cut into buckets, each padded
#: only to its own longest text (the result does not depend on it).
BUCKET = 8


def scene_box(means: Tensor) -> tuple[Tensor, Tensor]:
    """(3,) centre and (3,) half-extent of the centres' bounding box (half-extent >= 1e-6)."""
    lo, hi = means.min(dim=0).values, means.max(dim=0).values
    return (lo + hi) / 2, ((hi - lo) / 2).clamp_min(1e-6)


class ReferringField(nn.Module):
    """Learned referring features over a frozen Gaussian cloud.

    Args:
        means: (N, 3) the frozen Gaussian centres (world units).
        text_dim: D, the frozen text encoder's word-feature width.
        feature_dim: per-Gaussian feature size (16), initialised to zero.
        width: the shared width C of texts and Gaussians (128).
        hidden: hidden width of the three MLPs.
        attn_dim: A, width of the attention's queries and keys (default ``width``).
    """

    # Buffers (registered in __init__), declared so their type is not nn.Module.__getattr__'s.
    means: Tensor
    center: Tensor
    half_extent: Tensor

    def __init__(
        self,
        means: Tensor,
        text_dim: int,
        *,
        feature_dim: int = FEATURE_DIM,
        width: int = WIDTH,
        hidden: int = WIDTH,
        attn_dim: int | None = None,
    ) -> None:
        super().__init__()
        if means.ndim != 2 or means.shape[1] != 3 or means.shape[0] == 0:
            raise ValueError(f"means must be (N, 3) with N >= 1, got {tuple(means.shape)}")
        self.text_dim, self.feature_dim, self.width = int(text_dim), int(feature_dim), int(width)
        self.hidden, self.attn_dim = int(hidden), int(attn_dim or width)
        means = means.detach().float()
        center, half = scene_box(means)
        self.register_buffer("means", means, persistent=False)
        self.register_buffer("center", center)
        self.register_buffer("half_extent", half)
        self.features = nn.Parameter(torch.zeros(means.shape[0], self.feature_dim, device=means.device))
        self.text_mlp = mlp(self.text_dim, self.hidden, self.width)
        self.gauss_mlp = mlp(self.feature_dim, self.hidden, self.width)
        self.pos_mlp = mlp(3, self.hidden, self.width)
        self.query = nn.Linear(self.width, self.attn_dim)
        self.key = nn.Linear(self.width, self.attn_dim)
        self.value = nn.Linear(self.width, self.width)
        self.out = nn.Linear(self.width, self.width)
        self.to(means.device)

    @property
    def num_gaussians(self) -> int:
        return int(self.features.shape[0])

    def spec(self) -> dict:
        """The constructor's sizes (what a checkpoint needs to rebuild the module)."""
        return {
            "text_dim": self.text_dim,
            "feature_dim": self.feature_dim,
            "width": self.width,
            "hidden": self.hidden,
            "attn_dim": self.attn_dim,
        }

    def mlp_parameters(self) -> list[nn.Parameter]:
        """Every parameter except the per-Gaussian features."""
        return [p for name, p in self.named_parameters() if name != "features"]

    # ---- texts
    def encode_texts(self, words: Tensor, mask: Tensor) -> Texts:
        """Project frozen word features ``(T, L, D)`` with ``mask`` ``(T, L)`` (False at padding)."""
        if words.ndim != 3 or words.shape[2] != self.text_dim or mask.shape != words.shape[:2]:
            raise ValueError(
                f"words must be (T, L, {self.text_dim}) with a (T, L) mask, got {tuple(words.shape)}, {tuple(mask.shape)}"
            )
        m = mask.to(words.device).bool()
        mf = m[..., None].to(words.dtype)
        w = self.text_mlp(words) * mf
        total = w.sum(dim=1)
        values = self.out(self.value(w)) * mf
        scores = (values * total[:, None, :]).sum(dim=-1)
        embedding = total / mf.sum(dim=1).clamp_min(1.0)
        positions = torch.arange(1, m.shape[1] + 1, device=m.device)
        lengths = (m * positions).max(dim=1).values
        return Texts(w, m, self.key(w), values, total, scores, embedding, lengths)

    # ---- Gaussians
    def normalized_means(self, index: Tensor | None = None) -> Tensor:
        x = self.means if index is None else self.means[index]
        return (x - self.center) / self.half_extent

    def embed(self, index: Tensor | None = None) -> Tensor:
        """(n, C) ``h_g`` for the Gaussians ``index`` (all when None)."""
        f = self.features if index is None else self.features[index]
        return self.gauss_mlp(f) + self.pos_mlp(self.normalized_means(index))

    def responses(self, texts: Texts, index: Tensor | None = None) -> Responses:
        """Responses ``r`` (n, T) of the Gaussians ``index`` (all when None) to ``texts``."""
        return self.respond(texts, *self.gaussian_terms(index))

    def gaussian_terms(self, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(h, q)``: the (n, C) embeddings ``h_g`` of the Gaussians ``index`` (all when None) and their
        (n, A) attention queries ``W_q h_g``, which do not depend on the texts (compute them once for
        several batches of texts, :meth:`respond`)."""
        h = self.embed(index)
        return h, self.query(h)

    def respond(self, texts: Texts, h: Tensor, q: Tensor) -> Responses:
        """Responses ``r`` (n, T) to ``texts`` of the Gaussians whose :meth:`gaussian_terms` are ``(h, q)``."""
        scale = 1.0 / math.sqrt(self.attn_dim)
        bias = torch.zeros(texts.mask.shape, dtype=q.dtype, device=q.device).masked_fill(~texts.mask, float("-inf"))
        order = torch.argsort(texts.lengths, stable=True)
        parts = []
        for start in range(0, len(texts), BUCKET):
            idx = order[start : start + BUCKET]
            longest = max(1, int(texts.lengths[idx].max()))
            parts.append(
                _WordAttention.apply(q, texts.keys[idx, :longest], texts.scores[idx, :longest], bias[idx, :longest], scale)
            )
        attended = torch.cat(parts, dim=1)[:, torch.argsort(order)]
        return Responses(h @ texts.total.T + attended, h, q)

    def attention(self, q: Tensor, texts: Texts) -> Tensor:
        """(T, k, L) attention over each text's words of (T, k, A) queries ``q`` (text t's own rows)."""
        logits = torch.einsum("tka,tla->tkl", q, texts.keys) / math.sqrt(self.attn_dim)
        return torch.softmax(logits.masked_fill(~texts.mask[:, None, :], float("-inf")), dim=-1)

    def query_features(self, resp: Responses, texts: Texts, selected: Tensor) -> Tensor:
        """(T, C) ``f_q``: the mean of ``g'`` over each text's selected Gaussians.

        Args:
            resp: the responses (their ``h`` and ``q``).
            texts: the texts they answer.
            selected: (T, k) indices into the n Gaussians of ``resp`` (e.g. :func:`select_top`).
        """
        a_mean = self.attention(resp.q[selected], texts).mean(dim=1)
        return resp.h[selected].mean(dim=1) + torch.einsum("tl,tlc->tc", a_mean, texts.values)

    def g_prime(self, texts: Texts, index: Tensor | None = None) -> Tensor:
        """(n, T, C) ``g'`` materialised (a reference for tests and small inputs only)."""
        h = self.embed(index)
        q = self.query(h)
        logits = torch.einsum("na,tla->ntl", q, texts.keys) / math.sqrt(self.attn_dim)
        a = torch.softmax(logits.masked_fill(~texts.mask[None], float("-inf")), dim=-1)
        v = self.value(texts.words)
        return h[:, None, :] + self.out(torch.einsum("ntl,tlc->ntc", a, v))
