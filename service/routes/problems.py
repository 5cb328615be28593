"""``GET /problems`` and ``/problems/{slug}``: what each problem ``type`` the API answers with means.

Plain documentation pages, without a token (they hold nothing of the booth), served by the
service itself so the type references resolve on an offline booth PC.
"""

from __future__ import annotations

import html

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from service.problem_types import BY_SLUG, PROBLEM_TYPES, PROBLEMS_PATH, ProblemType
from service.schemas import problem_responses
from service.store import NotFoundError

router = APIRouter(prefix=PROBLEMS_PATH, tags=["problems"])
PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;max-width:46em;margin:2em auto;line-height:1.5}}code{{background:#eee}}</style>
</head><body>{body}</body></html>
"""


def _text(text: str) -> str:
    """Escaped text with `backticked` parts as code."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{part}</code>" if index % 2 else part for index, part in enumerate(parts))


def _section(kind: ProblemType) -> str:
    return (f'<h2 id="{kind.slug}">{html.escape(kind.title)}</h2><p><code>{kind.uri}</code>, HTTP {kind.status}</p>'
            f"<p>{_text(kind.meaning)}</p>")


@router.get("", response_class=HTMLResponse)
async def problem_index() -> HTMLResponse:
    """Every kind of problem the API answers with."""
    body = "<h1>Problem types of the booth calibration service</h1>" + "".join(map(_section, PROBLEM_TYPES))
    return HTMLResponse(PAGE.format(title="Problem types", body=body))


@router.get("/{slug}", response_class=HTMLResponse, responses=problem_responses(404))
async def problem_page(slug: str) -> HTMLResponse:
    """What one kind of problem means and what to do about it."""
    kind = BY_SLUG.get(slug)
    if kind is None:
        raise NotFoundError(f"no problem type {slug!r}; {PROBLEMS_PATH} lists them")
    return HTMLResponse(PAGE.format(title=html.escape(kind.title), body=_section(kind)))
