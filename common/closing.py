"""A resource that a ``with`` block closes: one way to write ``__enter__``/``__exit__`` for every owner of a
session, subscriber, renderer or file."""

from __future__ import annotations

from typing import Self


class Closing:
    """Subclasses define ``close()`` (idempotent); ``with X(...) as x:`` then closes x however the block ends."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
