"""Several clients streaming at once each get their share of the registrations."""

import threading
import time

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion.service import RegistrationService, create_session, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient

SIZE, SPACING = (40, 30), (0.5, 0.5)


def _slow_registration(pixels, spacing, init):
    time.sleep(0.05)  # the worker is the bottleneck: most frames must be dropped
    return init, 0.0


def _session(folder):
    rng = np.random.default_rng(7)
    volume = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))
    return create_session(folder, volume, np.eye(4), np.eye(4), np.eye(4),
                          tf.make_transform(None, [0.0, 0.0, 5.0]), [1.0, 2.0, 3.0],
                          [4.0, 5.0, 60.0], SIZE, SPACING,
                          settings={"consistency": {"max_pose_step_mm": None,
                                                    "max_pose_step_deg": None,
                                                    "max_similarity_ratio": None}})


def test_each_of_three_flooding_clients_gets_a_share(tmp_path):
    svc = RegistrationService(load_session(_session(tmp_path / "s")), _slow_registration,
                              igtl_port=0, http=False).start()
    pixels = np.full(SIZE[::-1], 7, np.uint8)
    ijk = np.diag([*SPACING, 1.0, 1.0])
    answered = [0, 0, 0]
    try:
        clients = [RecordingClient(*svc.igtl_address) for _ in range(3)]

        def flood(i):
            for k in range(40):  # 3 × 40 frames/s offered, about 20/s registered
                ts = 100.0 * (i + 1) + k / 40.0
                clients[i].send(p.pack_transform("FlangeToBase", np.eye(4), ts)
                                + p.pack_image("Image", pixels, ijk, ts))
                time.sleep(1.0 / 40.0)

        threads = [threading.Thread(target=flood, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        time.sleep(0.5)
        for i, c in enumerate(clients):
            lo, hi = 100.0 * (i + 1), 100.0 * (i + 1) + 1.0
            answered[i] = sum(1 for _, m in c.received
                              if m.header.device_name == "CTToPunctureBase"
                              and lo <= m.header.timestamp < hi)
            c.close()
    finally:
        svc.stop()
    total = sum(answered)
    assert total >= 10, answered
    # Turns between connections: none gets less than a fifth of what was registered.
    assert min(answered) >= total / 5, answered
