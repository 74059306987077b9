"""Stopping a long run cleanly on SIGINT / SIGTERM (shared by training and adaptation)."""

from __future__ import annotations

import signal
import threading

__all__ = ["GracefulStop"]


class GracefulStop:
    """Mixin for a run loop: SIGINT / SIGTERM set ``self._stop`` to the signal's name.

    The loop checks ``self._stop`` between steps, finishes the step, writes its checkpoint
    and returns; a second signal raises ``KeyboardInterrupt`` at once (the files stay
    consistent: every write is atomic). :meth:`_install` takes the handlers (main thread only,
    and only when ``self.install_signals``), :meth:`_uninstall` restores the previous ones.
    The class using it sets ``_stop = None``, ``_old_handlers = {}``, ``install_signals`` and
    provides ``_print(*args)``.
    """

    _stop: str | None
    _old_handlers: dict
    install_signals: bool

    def _print(self, *args) -> None:  # pragma: no cover - provided by the run class
        raise NotImplementedError

    def _on_signal(self, signum, _frame) -> None:
        if self._stop is not None:  # second signal: give up at once (files stay consistent)
            raise KeyboardInterrupt
        self._stop = signal.Signals(signum).name
        self._print(f"{self._stop} received: finishing the step and writing last.pt "
                    "(send again to abort at once)")

    def _install(self) -> None:
        if not self.install_signals or threading.current_thread() is not threading.main_thread():
            return
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old_handlers[s] = signal.signal(s, self._on_signal)

    def _uninstall(self) -> None:
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        self._old_handlers.clear()
