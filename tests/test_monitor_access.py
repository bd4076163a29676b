"""The dashboard's access token (services/monitor/web.py) over real HTTP on loopback: a dashboard
that listens beyond loopback opens only with the token it printed, once, then by the cookie it
set; the health probe stays open; one on loopback asks for nothing."""

import asyncio

import pytest
from aiohttp import ClientSession, CookieJar, web

from coaegis.services.monitor.core import MonitorState
from coaegis.services.monitor.web import SESSION_COOKIE, Dashboard, needs_token


class StillSource:
    def poll(self, state):
        pass


@pytest.mark.parametrize("host, asks", [("127.0.0.1", False), ("::1", False), ("localhost", False),
                                        ("127.0.0.2", False), ("0.0.0.0", True), ("::", True),
                                        ("192.168.1.20", True), ("head.example.org", True)])
def test_only_loopback_goes_without_a_token(host, asks):
    assert needs_token(host) is asks


async def _serve(token):
    runner = web.AppRunner(Dashboard(StillSource(), MonitorState(run="r", total_steps=10), token=token).app())
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    return runner, f"http://127.0.0.1:{runner.addresses[0][1]}"


@pytest.mark.integration
def test_the_token_opens_the_dashboard_once_then_the_cookie_does():
    async def scenario():
        runner, base = await _serve("s3cret-token")
        try:
            async with ClientSession() as stranger:
                for path in ("/", "/api/snapshot", "/api/events", "/static/app.js", "/?token=wrong"):
                    async with stranger.get(base + path) as r:
                        assert r.status == 401, path
                async with stranger.get(base + "/api/health") as r:
                    assert r.status == 200 and (await r.json())["ok"] is True
            async with ClientSession(cookie_jar=CookieJar(unsafe=True)) as user:  # (a browser keeps an IP's cookies)
                async with user.get(base + "/?token=s3cret-token", allow_redirects=False) as r:
                    assert r.status == 302 and r.headers["Location"] == "/"
                    cookie = r.cookies[SESSION_COOKIE]
                    assert cookie["httponly"] and cookie["samesite"] == "Strict"
                async with user.get(base + "/api/snapshot") as r:  # the cookie now
                    assert r.status == 200 and (await r.json())["status"]["total_steps"] == 10
                async with user.get(base + "/") as r:
                    assert r.status == 200
            async with ClientSession() as second:  # the URL has been used: it opens nothing more
                async with second.get(base + "/?token=s3cret-token", allow_redirects=False) as r:
                    assert r.status == 401
        finally:
            await runner.cleanup()
    asyncio.run(scenario())


@pytest.mark.integration
def test_a_dashboard_on_loopback_asks_for_nothing():
    async def scenario():
        runner, base = await _serve(None)
        try:
            async with ClientSession() as anyone:
                for path in ("/", "/api/snapshot", "/api/health"):
                    async with anyone.get(base + path) as r:
                        assert r.status == 200, path
        finally:
            await runner.cleanup()
    asyncio.run(scenario())
