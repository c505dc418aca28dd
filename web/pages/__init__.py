"""Server-rendered pages for therapists (children, a child's progress, a session, the live panel)
and the JSON routes they post to (corrections, notes). All behind the app's login gate."""

from fastapi import APIRouter

from gazetable.web.pages import api, children, live, session

router = APIRouter()
for _module in (api, children, session, live):
    router.include_router(_module.router)

__all__ = ["router"]
