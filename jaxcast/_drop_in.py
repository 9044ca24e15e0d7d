"""What the drop-ins (:mod:`jaxcast.trimesh`, :mod:`jaxcast.open3d`) share."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator


@contextlib.contextmanager
def installed_within(install: Callable[[], None], uninstall: Callable[[], None],
                     is_installed: Callable[[], bool]) -> Iterator[None]:
    """``install()`` inside the block; afterwards, installed or not as before it."""
    was = is_installed()
    install()
    try:
        yield
    finally:
        if not was:
            uninstall()
