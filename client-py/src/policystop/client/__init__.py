"""High-level client of the policystop server (proto/policystop/v1/policystop.proto).

A controller opens one `Session` per episode and calls `Session.step(obs, action)` every control
step. The session is **fail-closed**: whatever goes wrong between the controller and the server (a
missed step deadline, an unavailable server, a broken stream, any gRPC error) is answered with a
STOP `Decision` marked `fail_closed=True`; `step` never raises. Once a session has said STOP, every
later decision of that session says STOP too (the server's sticky stop, extended to the client's
own fail-closed stops).

Reconnect and replay (`open_session(..., reconnect=True)`): when the stream breaks (server
restarted, connection lost, idle timeout), the session keeps failing closed on every step while it
reopens a session with the same episode id on a fresh stream, replays every step the server had
accepted, checks that the replayed decisions match the recorded ones (same detector hash, same
indices, same scores) and then resumes. Reconnection never makes a step late: each `step` spends at
most its own deadline on it (opening, replaying), so a long replay spans several steps; attempts
follow an exponential backoff. After a resumption the scores are those of an uninterrupted run, but
**the halt stays sticky**: a session that failed closed keeps answering `stop=True` (reason
FAIL_CLOSED, `resumed=True`) until the caller explicitly calls `Session.resume()`, which clears the
client's own fail-closed stop (never a stop the server decided). A controller that halted the robot
must decide itself that it is safe to go on.

The package deliberately imports neither torch nor the simulation: a robot-side controller needs
only grpcio, protobuf and numpy, which is all the `policystop` distribution requires without its
`pipeline` extra.

Threading: each session owns one bidirectional gRPC stream, fed from a request queue and read by one
reader thread that pushes everything it receives onto a response queue; `step` waits on that queue
with the step deadline. `close()` half-closes the stream and joins the reader thread.

Modules, bottom to top: `errors`, `values` (decisions, detector descriptions, proto conversions),
`ledger` (steps sent and answered, the replay check), `stream` (one gRPC call and its reader
thread), `reconnect` (reopen and replay), `session`, `channel` (`StopCheckClient`).
"""

from policystop.client.channel import StopCheckClient
from policystop.client.errors import PolicyStopError, SessionOpenError
from policystop.client.session import Session
from policystop.client.stream import READER_THREAD_PREFIX
from policystop.client.values import (CalibrationInfo, Decision, DetectorInfo, EpisodeScores,
                                      FailClosedCause, StopReason)

__all__ = [
    "READER_THREAD_PREFIX",
    "CalibrationInfo",
    "Decision",
    "DetectorInfo",
    "EpisodeScores",
    "FailClosedCause",
    "PolicyStopError",
    "Session",
    "SessionOpenError",
    "StopCheckClient",
    "StopReason",
]
