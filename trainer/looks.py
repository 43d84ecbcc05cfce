"""Which look each synthetic sequence was rendered in, and whether validation shares one with
training (issue 26: model selection follows generalisation only if validation's looks were
never trained on).

``ingest synth`` records each sequence's look in its metadata (``SequenceMeta.extra["synth"]
["look"]``); drives of one look pool share the pool's ``look_seed``, else a drive's look is its
own seed's. Sequences of other sources record none and pass every check here.
"""

from __future__ import annotations

from core.store import ClipStore


def look_of(store: ClipStore, sequence: str) -> tuple[str, int] | None:
    """(world family, look seed) of a sequence ``ingest synth`` rendered; None for one with no
    recorded look."""
    look = (store.meta(sequence).extra.get("synth") or {}).get("look")
    if not isinstance(look, dict):
        return None
    seed = look.get("look_seed")
    return str(look.get("world")), int(look["seed"] if seed is None else seed)


def shared_looks(store: ClipStore, train: list[str], val: list[str]) -> list[tuple[str, str]]:
    """(validation sequence, training sequence) for each validation sequence rendered in a look
    some training sequence has too (the first such training sequence, in list order)."""
    trained: dict[tuple[str, int], str] = {}
    for name in train:
        key = look_of(store, name)
        if key is not None:
            trained.setdefault(key, name)
    return [(v, trained[k]) for v in val if (k := look_of(store, v)) in trained]


def known(store: ClipStore, sequences: list[str]) -> bool:
    """Whether any of ``sequences`` has a recorded look."""
    return any(look_of(store, s) is not None for s in sequences)


def problem(store: ClipStore, train: list[str], val: list[str]) -> str | None:
    """What is wrong when validation shares looks with training (a sentence naming the first
    pair and what to do), or None."""
    shared = shared_looks(store, train, val)
    if not shared:
        return None
    v, t = shared[0]
    family, seed = look_of(store, v)
    return (
        f"{len(shared)} of {len(val)} validation sequences share a look with training "
        f"(validation {v} and training {t}: {family} look {seed}), so model selection follows "
        "how well the training looks are fitted, not what carries to a look never trained on; "
        "render validation outside the training pool (`ingest synth` without --looks, or other "
        "seeds)"
    )
