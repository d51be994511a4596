"""State a law keeps in its optional C core (controllers/gyro/_law.c, controllers/electrostatic/_law.c)."""

from __future__ import annotations

import operator


def delegated(holder: str, name: str, doc: str) -> property:
    """The attribute ``name`` of ``self.<holder>``, read and written through ``self``."""
    def put(self: object, value: object) -> None:
        setattr(getattr(self, holder), name, value)
    return property(operator.attrgetter(f"{holder}.{name}"), put, doc=doc)
