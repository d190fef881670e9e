"""Bag replay in the browser: ``orbital_manipulation report --view BAG`` (the live page plus a time slider)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from orbital_manipulation.core.eye import rotation_angle
from orbital_manipulation.view.scene import CellView, ViewState


@dataclass
class Replay:
    """A recorded session as arrays on one time axis (s since the first joint sample)."""

    times: np.ndarray
    joint_names: list
    q: np.ndarray
    eye_times: np.ndarray
    eye_R: list
    status_times: np.ndarray
    status: list

    def state(self, t: float) -> ViewState:
        """The newest sample of every stream at time t."""
        i = max(0, int(np.searchsorted(self.times, t, side="right")) - 1)
        st = ViewState(joint_names=self.joint_names, joints=list(self.q[i]), time=float(t))
        if len(self.eye_times):
            k = max(0, int(np.searchsorted(self.eye_times, t, side="right")) - 1)
            st.eye_R = self.eye_R[k]
        if len(self.status_times):
            k = max(0, int(np.searchsorted(self.status_times, t, side="right")) - 1)
            st.status = self.status[k]
        if st.eye_R is not None:
            st.eye_angle = rotation_angle(st.eye_R)
        return st


def load_replay(bag):
    """(cell, controller params, Replay) of a bag, read with the bag layer's reader."""
    from orbital_manipulation.bags.data import load

    data = load(bag)
    if len(data.times) == 0:
        raise ValueError(f"{bag}: no paired joint samples of both arms")
    rep = Replay(np.asarray(data.times, float), list(data.cell.joint_names), np.asarray(data.q, float),
                 np.asarray(data.eye_times, float), list(data.eye_R), np.asarray(data.status_times, float),
                 list(data.status))
    return data.cell, data.params, rep


def serve_bag(bag, host: str = "127.0.0.1", port: int = 8080, block: bool = True):
    """``report --view BAG``: the same page with a time slider and a play toggle."""
    cell, params, rep = load_replay(bag)
    view = CellView(cell, params, cell.urdf(), host=host, port=port, title=f"replay {bag}",
                    expect_eye=bool(len(rep.eye_times)))
    t_end = float(rep.times[-1])
    g = view.server.gui
    with g.add_folder("replay"):
        slider = g.add_slider("time (s)", min=0.0, max=max(t_end, 1e-3), step=0.01, initial_value=0.0)
        play = g.add_checkbox("play", False)
        speed = g.add_slider("speed", min=0.1, max=4.0, step=0.1, initial_value=1.0)

    @slider.on_update
    def _(_evt):
        view.update(rep.state(float(slider.value)), image_period=0.0)

    view.update(rep.state(0.0), image_period=0.0)
    stop = threading.Event()

    def player():
        last = time.monotonic()
        while not stop.wait(1.0 / 30.0):
            now = time.monotonic()
            if play.value:
                t = float(slider.value) + (now - last) * float(speed.value)
                slider.value = 0.0 if t > t_end else round(t, 2)
            last = now

    threading.Thread(target=player, daemon=True, name="replay-player").start()
    view.stop_player = stop
    view.slider, view.play = slider, play
    print(f"replaying {bag} ({t_end:.2f} s) at {view.url}  (Ctrl-C to stop)", flush=True)
    if not block:
        return view
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        view.stop()
    return view
