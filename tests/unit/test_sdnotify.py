"""sd_notify against a real unix datagram socket standing in for systemd."""

import socket

from gazetable.service.sdnotify import Notifier


def _listener(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(1.0)
    return s, path


def test_ready_watchdog_and_stopping_reach_the_socket(tmp_path, monkeypatch):
    s, path = _listener(tmp_path)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    n = Notifier(socket_path=path)
    assert n.enabled and n.watchdog_interval_s == 1.0
    n.ready("running on twin")
    assert s.recv(256) == b"READY=1\nSTATUS=running on twin"
    n.watchdog()
    assert s.recv(256) == b"WATCHDOG=1"
    n.watchdog()  # within the interval: rate limited, nothing sent
    n.stopping()
    assert s.recv(256) == b"STOPPING=1"
    n.close()
    s.close()


def test_without_systemd_it_is_silent(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    n.ready()
    n.watchdog()
    n.close()
