"""What a policy is, without torch: the choices :mod:`optocool.policy` implements and the sizes of
the network it builds.

The config's rules (:mod:`optocool.config`), the command line's help and the machine's memory
estimate (:mod:`optocool.machine`) read these declarations; :mod:`optocool.policy` builds its
networks from the same widths (so the estimate is the network's own count, tested against torch's).
This module imports nothing of optocool and not torch (the config imports it).
"""

from __future__ import annotations

#: policy.kind: 'mlp' the current observation only (paper); 'history' a window of past rows
KINDS = ("mlp", "history")
#: policy.normalize (kind = 'history'): 'window' scale-free window and its log rms, 'fixed' as it is
NORMALIZE = ("fixed", "window")
#: policy.head: 'softmax' free logits (paper), 'gaussian' a discretised Gaussian over the levels
HEADS = ("softmax", "gaussian")
#: readouts of a policy's logits (optocool.policy.Readout): 'sample' draws from pi, the others are
#: deterministic
READOUTS = ("argmax", "mean", "dither", "sample")
#: eval.readout: the deterministic readouts (a test and a validation are repeatable)
DETERMINISTIC_READOUTS = tuple(r for r in READOUTS if r != "sample")


def input_width(kind: str, obs_dim: int, history: int = 16, normalize: str = "window") -> int:
    """Inputs F of the policy network: the observation (``mlp``), or (``history``) its window of
    k = ``history`` rows (observation and previous action), with the window's log rms when
    ``normalize = 'window'``."""
    if kind == "history":
        return history * (obs_dim + 1) + (1 if normalize == "window" else 0)
    return obs_dim


def dense_weights(width_in: int, hidden, width_out: int) -> int:
    """Weights and biases of a dense network (width_in, *hidden, width_out)."""
    w = [int(width_in), *(int(h) for h in hidden), int(width_out)]
    return sum((a + 1) * b for a, b in zip(w, w[1:]))


def head_outputs(head: str, n_actions: int) -> int:
    """Outputs of the dense layers under ``head``: a logit per action (softmax) or the Gaussian's
    one centre (gaussian; its log sigma is one further weight, :func:`head_weights`)."""
    return n_actions if head == "softmax" else 1


def head_weights(head: str) -> int:
    """Weights of the head itself, after the dense layers: none (softmax), log sigma (gaussian)."""
    return 0 if head == "softmax" else 1


def policy_weights(policy, obs_dim: int, n_actions: int) -> int:
    """Every trained weight of the policy network of ``policy`` (a :class:`optocool.config.PolicyConfig`)."""
    width = input_width(policy.kind, obs_dim, policy.history, policy.normalize)
    return dense_weights(width, policy.hidden, head_outputs(policy.head, n_actions)) + head_weights(policy.head)


def sequence_bytes_per_step(policy, obs_dim: int) -> int:
    """Memory [bytes] per rollout step of the batched recomputation's inputs
    (``features_sequence``): nothing extra for ``mlp`` (the observations themselves), for
    ``history`` every step's window of F features and its parts (float32, 8 F)."""
    if policy.kind != "history":
        return 0
    return 8 * input_width(policy.kind, obs_dim, policy.history, policy.normalize)
