"""The intraoperative registration service (``usnav serve``): OpenIGTLink + HTTP, persistent.

Seed 003 (Lei et al., "Robotic needle insertion with 2D ultrasound – 3D CT
fusion guidance", §II-C) streams images and poses between its modules over
OpenIGTLink at 10 Hz; this package is the module that receives the live 2D
US frame and the imaging arm's pose, registers the frame to the 3D US volume
(seed 003 §IV-C, :mod:`fusion.mrf`) and sends back where the CT and the
planned target are in the puncture robot's base (eq. 1/8).

- :mod:`.session` — the session folder and ``create_session``/``load_session``;
- :mod:`.protocol` — OpenIGTLink framing and message bodies;
- :mod:`.igtl_server` — the multi-client selector loop;
- :mod:`.plus_client` — frames from PlusServer, as its client (``usnav serve --plus``);
- :mod:`.http_api` — ``/healthz``, ``/status``, ``POST /register``;
- :mod:`.store` — the SQLite record of every request and result;
- :mod:`.lock` — one running service per session folder (``flock``);
- :mod:`.engine` — warm start, the transform chain, newest frame wins;
- :mod:`.registration` — the registration interface and its MRF implementation;
- :mod:`.service` — all of it together (:class:`RegistrationService`).

Elsewhere, by kind: the simulated case with ground truth is
:mod:`fusion.phantoms.service_case` (a stand-in PlusServer replaying it or a
recording, :mod:`fusion.phantoms.plus_replay`), the commands ``usnav serve`` and
``usnav session`` are :mod:`fusion.cli.service`, ``usnav bench service`` is
:mod:`fusion.bench.service`.
"""

from fusion.service.service import RegistrationService
from fusion.service.session import Session, create_session, load_session

__all__ = ["RegistrationService", "Session", "create_session", "load_session"]
