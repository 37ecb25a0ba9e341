"""The dashboard token guard's ordering (dashboard/auth.py): a viewer's edit of a shared input is put back before an
authorised Apply that viser handles after it can read it.

viser awaits a coroutine callback on its event loop while it handles the message (and only then takes the next one),
but hands a plain function to a thread pool. The test drives both handlers as viser's `_handle_gui_updates` does:
the edit's value is set, the update callbacks awaited, then the click's callbacks awaited."""

from __future__ import annotations

import asyncio
import inspect
from types import SimpleNamespace

from dashboard.auth import DashboardAuth


class _Server:
    def on_client_connect(self, _cb):
        pass

    def on_client_disconnect(self, _cb):
        pass


class _Handle:
    def __init__(self, value):
        self.value, self.label, self.update_cb = value, "λ", []

    def on_update(self, cb):
        self.update_cb.append(cb)


class _Client:
    def __init__(self, client_id):
        self.client_id, self.notes = client_id, []

    def add_notification(self, title, body, **_kw):
        self.notes.append(title)


async def _viser_update(handle, client, value):
    handle.value = value                      # viser mutates (and broadcasts) first ...
    for cb in handle.update_cb:               # ... then awaits coroutine callbacks, in message order
        assert inspect.iscoroutinefunction(cb), "a threaded guard could run after the next message"
        await cb(SimpleNamespace(client=client, target=handle))


def test_a_viewers_edit_is_put_back_before_a_later_authorised_apply_reads_it():
    auth = DashboardAuth(_Server(), "token-for-tests")
    field = _Handle("10")
    auth.guard(field)
    viewer, editor = _Client(1), _Client(2)
    auth._authorised.add(editor.client_id)
    seen = []
    apply = auth.acting("Apply changes", lambda _e: seen.append(field.value))
    assert inspect.iscoroutinefunction(apply)

    async def messages():
        await _viser_update(field, viewer, "99")              # the viewer types 99 ...
        await apply(SimpleNamespace(client=editor))           # ... the editor's Apply comes right after
        await apply(SimpleNamespace(client=viewer))           # the viewer's own Apply is refused
        await _viser_update(field, editor, "20")              # the editor's edit stays
        await apply(SimpleNamespace(client=editor))

    asyncio.run(messages())
    assert seen == ["10", "20"]
    assert field.value == "20"
    assert viewer.notes == ["Refused: token required", "Refused: token required"]   # the edit, then the Apply
    assert auth.refused == 2 and editor.notes == []


def test_without_a_token_nothing_is_guarded_and_every_click_acts():
    auth = DashboardAuth(_Server(), None)
    field = _Handle("10")
    auth.guard(field)
    assert field.update_cb == []
    seen = []
    asyncio.run(auth.acting(lambda _e: "run Start", lambda _e: seen.append("ran"))(SimpleNamespace(client=_Client(1))))
    assert seen == ["ran"]
