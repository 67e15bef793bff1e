"""``python -m app``: run the browser app (same options as ``polarmpc app``)."""

from __future__ import annotations

from .server import main

raise SystemExit(main())
