"""pyserial URL handler ``grblsim://<name>``: a port served by an in-process
:class:`tests.mocks.grbl_sim.GrblSim` (pyserial finds this module through
``serial.protocol_handler_packages``, as it finds its own ``loop://``)."""

from __future__ import annotations

import errno

from serial.serialutil import PortNotOpenError, SerialBase, SerialException


class Serial(SerialBase):
    """The client side of a simulated GRBL board. ``exclusive=True`` refuses a second client
    (EBUSY), as the kernel's lock does on a real port."""

    def open(self) -> None:
        from tests.mocks.grbl_sim import lookup

        if self.is_open:
            raise SerialException("port already open")
        self._sim = lookup(self.portstr)
        if self._exclusive and self._sim.client_open:
            raise SerialException(errno.EBUSY, f"could not exclusively lock port {self.portstr}: "
                                  "[Errno 11] Resource temporarily unavailable")
        self._sim.attach()
        self.is_open = True

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            self._sim.detach()

    def _reconfigure_port(self) -> None:
        pass  # baud rate, parity … mean nothing in process

    def from_url(self, url: str) -> str:
        return url

    def _check(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def in_waiting(self) -> int:
        self._check()
        return self._sim.waiting()

    def read(self, size: int = 1) -> bytes:
        self._check()
        return self._sim.take(size, self._timeout)

    def write(self, data) -> int:
        self._check()
        data = bytes(data)
        self._sim.receive(data)
        return len(data)

    def reset_input_buffer(self) -> None:
        self._check()
        self._sim.drop_input()

    def reset_output_buffer(self) -> None:
        self._check()

    def flush(self) -> None:
        self._check()

    # modem lines: a simulated board has none worth reading
    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass
