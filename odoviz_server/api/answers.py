"""Encoded JSON answers of routes that are pure functions of loaded trajectories (their poses, a
sampling, a match), kept in a byte-bounded LRU on ``app.state`` and answered from it.

A trajectory's id changes whenever its file, companions, parser or conf do, so an answer keyed by
the ids and the request's parameters never goes stale; the bound (:data:`ANSWERS_MAX_BYTES`)
only limits memory. A hit is answered on the event loop, with no thread hand-off; a miss computes
in the thread pool (numpy work and encoding can take milliseconds), and an error is never cached.
Answers are the same for every user (the data root is shared), so one cache serves all of them.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Annotated

from fastapi import Depends, Request, Response
from fastapi.concurrency import run_in_threadpool

from odoviz_server.model.bytes_lru import BytesLRU

#: Bytes of encoded answers kept at most (docs/limits.md).
ANSWERS_MAX_BYTES = 64 << 20
JSON_MEDIA_TYPE = "application/json"


async def get_answers(request: Request) -> BytesLRU:
    """The app's answer cache (``app.state.answers``, made by ``create_app``)."""
    answers: BytesLRU = request.app.state.answers
    return answers


AnswersDep = Annotated[BytesLRU, Depends(get_answers)]


async def cached_json(answers: BytesLRU, key: Hashable, encode: Callable[[], bytes]) -> Response:
    """The JSON answer of ``key``: from ``answers``, else ``encode()`` in the thread pool, kept.

    Args:
        key: everything the bytes depend on (route name, trajectory ids, parameters), hashable.
        encode: makes the answer's bytes; its exceptions propagate and nothing is kept.
    """
    data = answers.get(key)
    if data is None:
        data = await run_in_threadpool(encode)
        answers.put(key, data)
    return Response(data, media_type=JSON_MEDIA_TYPE)
