"""SDO access of the master: canopen's client made tolerant of this process's own stalls and
of late answers (:func:`stall_tolerant_sdo`), and one read / write of an object that names the
node and the object when it fails (:func:`sdo_read`, :func:`sdo_write`)."""

from __future__ import annotations

import logging
import queue
import struct
import time

import can
import canopen
from canopen.sdo.constants import (ABORT_TIMED_OUT, REQUEST_DOWNLOAD, REQUEST_UPLOAD, RESPONSE_ABORTED,
                                   RESPONSE_DOWNLOAD, RESPONSE_UPLOAD)

from drivers.base import DriverError

logger = logging.getLogger(__name__)

# what an SDO transfer can end in: an abort, no answer, an unknown object, or the interface
# refusing the frames (python-can's errors; the OS's for a socketcan interface gone down)
SDO_ERRORS = (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError, can.CanError, OSError)


def _entry(sdo: canopen.sdo.SdoClient, index: int, sub: int):
    """The SDO variable of 0x<index>:<sub>. (Not ``hasattr(entry, "raw")``: on a variable that
    is the SDO upload itself, which made every read two and every write a read first.)"""
    entry = sdo[index]
    return entry if not sub and isinstance(entry, canopen.sdo.SdoVariable) else entry[sub]


def sdo_read(sdo: canopen.sdo.SdoClient, label: str, index: int, sub: int = 0):
    """The value of 0x<index>:<sub> of the node ``label``; :class:`DriverError` if it fails."""
    try:
        return _entry(sdo, index, sub).raw
    except SDO_ERRORS as exc:
        raise DriverError(f"{label}: SDO read of 0x{index:04X}:{sub} failed: {exc}") from exc


def sdo_write(sdo: canopen.sdo.SdoClient, label: str, index: int, sub: int, value) -> None:
    """Write 0x<index>:<sub> of the node ``label``; :class:`DriverError` if it fails."""
    try:
        _entry(sdo, index, sub).raw = value
    except SDO_ERRORS as exc:
        raise DriverError(f"{label}: SDO write of 0x{index:04X}:{sub} = {value!r} failed: {exc}") from exc


def stall_tolerant_sdo(sdo: canopen.sdo.SdoClient, slice_s: float = 0.01) -> canopen.sdo.SdoClient:
    """Make ``sdo`` wait ``RESPONSE_TIMEOUT`` s of this process's own running time for an answer,
    and take only the answer to its own request.

    canopen's client waits once for the whole timeout, so a stall of this process (a full
    garbage collection holding the GIL, the process not scheduled) counts against the server,
    which may live in this very process (the emulated bus) and was stalled with it. Here the
    wait is in slices of ``slice_s``: a slice that comes back late by more than its length was
    this process's stall, and extends the deadline by as much. And an answer that comes after
    its request was given up on (timed out, sent again) is the next request's answer for
    canopen: "Node returned a value for 0x6064:00 instead" or "Unexpected response 0x43". Here
    an answer to an initiate request that names another object, or is no initiate answer, is
    dropped (the late answer of an earlier request). The rest (retries, abort) is canopen's.
    """
    def wait_response() -> bytes:
        timeout = sdo.RESPONSE_TIMEOUT
        clock = time.monotonic
        deadline = clock() + timeout
        while True:
            before = clock()
            wait = min(slice_s, max(deadline - before, 0.0))
            try:
                return sdo.responses.get(block=True, timeout=wait)
            except queue.Empty:
                now = clock()
                late = now - before - wait
                if late > slice_s:
                    deadline += late
                if now >= deadline:
                    raise canopen.SdoCommunicationError("No SDO response received") from None

    def checked(response: bytes) -> bytes:
        if response[0] == RESPONSE_ABORTED:
            abort_code, = struct.unpack_from("<L", response, 4)
            raise canopen.SdoAbortedError(abort_code)
        return response

    def read_response() -> bytes:
        return checked(wait_response())

    def answers(request, response) -> bool:
        ccs = request[0] & 0xE0
        if ccs not in (REQUEST_DOWNLOAD, REQUEST_UPLOAD):
            return True                                  # segments, blocks: canopen checks them
        scs = response[0] & 0xE0
        expected = RESPONSE_DOWNLOAD if ccs == REQUEST_DOWNLOAD else RESPONSE_UPLOAD
        return scs in (expected, RESPONSE_ABORTED) and bytes(response[1:4]) == bytes(request[1:4])

    def read_answer(request) -> bytes:
        while True:
            response = wait_response()
            if answers(request, response):
                return checked(response)
            logger.info("SDO 0x%03X: dropped a late answer to an earlier request: %s", sdo.tx_cobid,
                        bytes(response).hex())

    def request_response(sdo_request):
        retries_left = sdo.MAX_RETRIES
        if not sdo.responses.empty():
            sdo.responses = queue.Queue()
        while True:
            sdo.send_request(sdo_request)
            try:
                return read_answer(sdo_request)
            except canopen.SdoCommunicationError as exc:
                retries_left -= 1
                if not retries_left:
                    sdo.abort(ABORT_TIMED_OUT)
                    raise
                logger.warning(str(exc))

    sdo.read_response = read_response          # instance attributes shadow the methods
    sdo.request_response = request_response
    return sdo
