"""One host link to the virtual camera, whatever the framing: the responder's side of the
transaction table (:class:`capture.ptp.session.Responder`) between parsed wire events and
the camera's operations.

``receive(event)`` takes what the host's parser produced; once a command (and its data-out
phase) is complete it asks the camera, passes the reply through the table and returns it as
the transfers to write, with the wire fault knobs applied. An initiator that breaks the
table raises :class:`~capture.errors.PtpProtocolError`: the transport drops the link.

Objects
-------
Link, MAX_DATA_OUT, Transfers
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, Sequence

from capture.ptp.session import (Command, DataChunk, DataEnd, DataStart, Responder, Response,
                                 TxState, WireEvent, as_view)

if TYPE_CHECKING:
    from sim.ptp_camera.device import VirtualPtpCamera
    from sim.ptp_camera.operations import Reply

#: the largest data-out phase the camera accepts (property values, EOS records are tiny)
MAX_DATA_OUT = 1 << 20

#: what a link hands its transport: transfers (each a list of buffers), and whether the
#: link must drop after writing them
Transfers = tuple[list[list[Any]], bool]


class Framing(Protocol):
    """The encoders a link needs (:class:`~capture.ptp.session.UsbFraming`,
    :class:`~capture.ptp.ptpip.PtpIpFraming`)."""

    name: str

    def data(self, code: int, tid: int, payload: Any) -> list[Any]: ...

    def response(self, code: int, tid: int, params: Sequence[int] = ()) -> bytes: ...


class Link:
    """The camera as one host sees it over one framing (see module docstring)."""

    def __init__(self, camera: VirtualPtpCamera, framing: Framing):
        self.camera = camera
        self.framing = framing
        self.conn = camera.connect()
        self.tx = Responder(MAX_DATA_OUT)
        self._cmd: Command | None = None
        self._data = bytearray()

    def receive(self, ev: WireEvent) -> Transfers | None:
        """One event from the host; the reply's transfers once the command is complete."""
        self.tx.receive(ev)
        if isinstance(ev, Command):
            self._cmd, self._data = ev, bytearray()
            return self._answer(None) if self.tx.state is TxState.SENT else None
        if isinstance(ev, DataChunk):
            self._data += ev.data
        elif isinstance(ev, DataEnd) and self.tx.state is TxState.AWAIT_RESPONSE:
            return self._answer(bytes(self._data))
        return None

    def cancel(self) -> None:
        """The host cancelled the transaction in progress."""
        self.tx.cancel()
        self._cmd, self._data = None, bytearray()

    def close(self) -> None:
        self.camera.disconnect(self.conn)

    def _answer(self, data: bytes | None) -> Transfers:
        cmd = self._cmd
        assert cmd is not None      # the table lets a reply follow only a command
        self._cmd = None
        return self._wire(cmd, self.camera.handle(self.conn, cmd, data))

    def _wire(self, cmd: Command, reply: Reply) -> Transfers:
        tid = cmd.transaction_id
        transfers = []
        if reply.data is not None:
            mv = as_view(reply.data)
            for ev in (DataStart(cmd.code, tid, len(mv)), DataChunk(tid, mv), DataEnd(tid)):
                self.tx.send(ev)
            bufs, drop = self.camera.faults.bend_data(
                self.framing, self.framing.data(cmd.code, tid, reply.data), len(mv), reply.object_data)
            transfers.append(bufs)
            if drop:
                self.tx.abort()
                return transfers, True
        self.tx.send(Response(reply.code, tid, reply.params))
        transfers.append([self.framing.response(reply.code, tid, reply.params)])
        return transfers, False
