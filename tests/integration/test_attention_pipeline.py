"""The attention stages end to end: depth frames -> objects -> map -> posterior -> episodes.

Frames come from the observation twin's box scene (real depth and colour through the rig's
table camera), gaze from the observation twin's noise model, priors into a real SQLite store.
"""

from __future__ import annotations

import json

import numpy as np

from gazetable.core.rig import default_rig
from gazetable.core.types import ELSEWHERE, Cue, Frame, FrameSet, GazeRay
from gazetable.drivers.twin.observation import Box, BoxScene, NoiseModel, ObservationTwin
from gazetable.service.attention import AttentionStage, EpisodeStage, EventInbox, MapStage, ObjectsStage
from gazetable.service.attention.prepared import MapLabelsStage
from gazetable.service.attention.saliency_stage import SaliencyStage
from gazetable.service.attention.prior import PRIOR_KEY, PriorBook
from gazetable.service.stage import FrameContext
from gazetable.service.store import Store

RIG = default_rig()
TOP = RIG.sensor("oak_table")
MS = 1_000_000


def test_stages_find_the_looked_at_object_and_score_joint_attention(tmp_path):
    boxes = [Box(1, (-200.0, 200.0, 30.0), (60.0, 60.0, 60.0), (30, 30, 220)),
             Box(2, (-150.0, -220.0, 40.0), (90.0, 90.0, 80.0), (220, 60, 30))]
    img, depth, _ = BoxScene(boxes, seed=0).render(TOP.camera, TOP.T_table_sensor, depth_noise_mm=1.0)
    store = Store(tmp_path / "g.sqlite")
    try:
        priors = PriorBook(store)
        inbox = EventInbox()
        stages = [ObjectsStage(), MapStage(voxel_mm=10.0, stride=6), SaliencyStage(period_s=0.0), MapLabelsStage(),
                  AttentionStage(priors=priors, map_voxel_mm=10.0, heatmap_sensor="oak_table"),
                  EpisodeStage(inbox=inbox, priors=priors)]
        twin = ObservationTwin(RIG, seed=1, noise=NoiseModel(mae_h_deg=(1.0, 1.5, 2.0), mae_v_deg=(1.0, 1.5, 2.0)))
        episodes, maps = [], []
        red_id = None
        for i in range(40):
            t = i * 33
            fs = FrameSet(i, t * MS, {"oak_table": Frame("oak_table", i, t * MS, img, depth)})
            ctx = FrameContext(fs, RIG, child_code="C007")
            target = np.array(boxes[0].centre_mm) if i >= 10 else np.array([650.0, 0.0, 350.0])
            ctx.gaze = twin.gaze_at(target, t * MS)
            if i == 8:
                red_id = next(o.object_id for o in ctx_prev.objects if o.label.endswith("red box"))
                inbox.put_cue(Cue(t * MS, "robot", red_id, "cue1"))
            for st in stages:
                st.process(fs, ctx)
            episodes += ctx.episodes
            maps.append(ctx.attention.map_target)
            ctx_prev = ctx
        labels = {o.object_id: o.label for o in ctx.objects}
        assert sorted(v for k, v in labels.items() if k.startswith("obj")) == ["blue box", "small red box"]
        assert maps[5] == "robot" and maps[-1] == red_id
        ja = [e for e in episodes if e.kind == "joint_attention"]
        assert len(ja) == 1 and ja[0].success and 0.0 < ja[0].latency_s < 0.6
        assert any(e.kind == "eye_contact" for e in episodes)
        stored = json.loads(store.get_child_param("C007", PRIOR_KEY))
        assert len(stored["samples"]) == 1  # the confirmed fixation taught the prior
        assert len(stored["others"]) == 1 and len(stored["others"][0]) == 1  # with the blue box beside it
        assert ctx.attention_map is not None and float(ctx.attention_map.weights.max()) > 0
        mass = ctx.attention_map.mass
        assert max(mass, key=mass.get) == red_id  # the looked-at object holds the most attention
        hm = ctx.attention_map.heatmap
        assert hm.shape == depth.shape and float(hm.max()) == 1.0
        # bad input: NaN gaze, ray from inside the head pointing away: elsewhere, low confidence
        for bad in (GazeRay(2 * 10**9, (np.nan, 0.0, 0.0), (1.0, 0.0, 0.0), 0.9, "cam"),
                    GazeRay(2 * 10**9, tuple(RIG.child_eye_mm), (-1.0, 0.0, 0.0), 0.9, "cam")):
            ctx = FrameContext(fs, RIG, child_code="C007", gaze=bad)
            for st in stages:
                st.process(fs, ctx)
            assert ctx.attention.map_target == ELSEWHERE and ctx.attention.gaze_confidence <= 0.2
    finally:
        store.close()
