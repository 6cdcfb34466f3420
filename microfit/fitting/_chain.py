"""The chain file of a posterior run: save (atomically) and resume.

A ``.npz`` file (numpy's zip of arrays, read with ``allow_pickle=False``) holding every step
of every walker, the log-probabilities, the acceptance counts, emcee's random state and a JSON
``meta`` record: the format tag :data:`CHAIN_FORMAT` and the *fingerprint* of the problem
(model, sampled entries, walkers, loss, likelihood, priors, fixed values, table digest, dtype).
A chain is resumed only by the problem it belongs to; a damaged or cut file gives one
:class:`ValueError` naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["CHAIN_FORMAT", "SavedChain", "fingerprint", "save_chain", "load_chain"]

#: Format tag of the saved chain (``.npz``).
CHAIN_FORMAT = "microfit.chain/1"

_ARRAYS = ("chain", "log_prob", "accepted", "rng_keys", "rng_pos", "rng_has_gauss",
           "rng_cached_gaussian")


class SavedChain(NamedTuple):
    """A chain read back from its file."""

    chain: np.ndarray
    """``(steps, walkers, P)`` positions."""
    log_prob: np.ndarray
    """``(steps, walkers)`` log-probabilities."""
    accepted: np.ndarray
    """Accepted proposals per walker."""
    random_state: tuple
    """emcee's random state after the last step (``numpy.random.RandomState.get_state()``)."""
    meta: dict


def table_digest(table):
    """SHA-256 of a table's directions, values, sigma and weights."""
    h = hashlib.sha256()
    for a in (table.wi, table.wo, table.values, table.sigma, table.weight):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def fingerprint(target, table, walkers, dtype):
    """What a saved chain must match to be resumed (JSON-able)."""
    return {
        "model": repr(target.model),
        "labels": list(target.labels),
        "walkers": int(walkers),
        "loss": target.loss,
        "likelihood": target.likelihood,
        "df": target.df if target.likelihood == "student-t" else None,
        "sigma": target.sigma_mode,
        "sigma_known": target.s_known if target.sigma_mode == "known" else None,
        "priors": target.prior_doc,
        "fixed": {k: np.asarray(v).tolist() for k, v in target.fixed.items()},
        "table": {"n_samples": table.n_samples, "channels": list(table.channels),
                  "digest": table_digest(table)},
        "dtype": dtype,
    }


def save_chain(path, chain, log_prob, accepted, random_state, meta):
    """Write the chain to ``path`` atomically (a reader sees the old file or the new one)."""
    from ..io.atomic import atomic_write

    name, keys, pos, has_gauss, cached = random_state
    buf = io.BytesIO()
    np.savez(
        buf,
        chain=chain,
        log_prob=log_prob,
        accepted=accepted,
        rng_keys=np.asarray(keys, dtype=np.uint32),
        rng_pos=np.int64(pos),
        rng_has_gauss=np.int64(has_gauss),
        rng_cached_gaussian=np.float64(cached),
        meta=np.array(json.dumps(dict(meta, rng=name))),
    )
    atomic_write(path, buf.getvalue(), force=True)


def load_chain(path, expected):
    """The :class:`SavedChain` at ``path``, checked against the ``expected`` fingerprint.

    Raises
    ------
    ValueError
        The file is not a readable chain file (damaged, cut short, another format) or holds
        the chain of a different problem; the message names the file.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            stored = {k: data[k] for k in _ARRAYS}
        state = (meta["rng"], stored["rng_keys"], int(stored["rng_pos"]),
                 int(stored["rng_has_gauss"]), float(stored["rng_cached_gaussian"]))
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile,
            zlib.error) as err:
        raise ValueError(f"{path}: not a readable {CHAIN_FORMAT} chain file (damaged or cut "
                         f"short: {err}); delete it or use another chain path") from None
    if not isinstance(meta, dict) or meta.get("format") != CHAIN_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{path}: not a {CHAIN_FORMAT} chain file (format {found!r})")
    saved = meta.get("fingerprint", {})
    for key, value in expected.items():
        if json.dumps(saved.get(key), sort_keys=True) != json.dumps(value, sort_keys=True):
            raise ValueError(
                f"{path}: the saved chain belongs to a different problem ({key} differs: saved "
                f"{saved.get(key)!r}, now {value!r}); use another chain path or delete the file"
            )
    chain, log_prob = stored["chain"], stored["log_prob"]
    fits = (chain.ndim == 3 and log_prob.shape == chain.shape[:2]
            and stored["accepted"].shape == chain.shape[1:2])
    if "labels" in expected:
        fits = fits and chain.shape[2] == len(expected["labels"])
    if not fits:
        raise ValueError(f"{path}: a damaged {CHAIN_FORMAT} chain file (array shapes "
                         f"{chain.shape}, {log_prob.shape} do not fit together)")
    return SavedChain(chain, log_prob, stored["accepted"], state, meta)
