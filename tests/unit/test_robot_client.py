"""The robot client's parts: schema decoding, speech rate limiting, trial scripts, espeak WAVs."""

import json
import shutil
import time
import wave

import numpy as np
import pytest

from gazetable.robot.messages import Decoder, schema_dir
from gazetable.robot.speech import PrintSpeech, Speaker, make_backend
from gazetable.robot.trials import TrialScriptError, describe, load_script

EXAMPLE = schema_dir().parent.parent / "robot" / "examples" / "trials.toml"


def test_decoder_accepts_valid_and_counts_malformed():
    dec = Decoder()
    assert "gazetable.episode/1" in dec.known() and "gazetable.cue/1" in dec.known()
    ok = {"schema": "gazetable.cue/1", "t_ns": 5, "who": "robot", "target_id": "obj1", "cue_id": "c"}
    assert dec.decode(json.dumps(ok).encode()) == ok
    bad = [b"\xff\xfe", b"[1,2]", b'{"schema": "gazetable.nope/1"}', json.dumps({**ok, "who": "cat"}).encode(),
           b"not json"]
    for b in bad:
        assert dec.decode(b, key="gazetable/t/cue") is None
    assert dec.malformed_total == len(bad)


def test_random_garbage_never_raises():
    dec = Decoder()
    rng = np.random.default_rng(0)
    for _ in range(2000):
        dec.decode(rng.integers(0, 256, rng.integers(0, 64)).astype(np.uint8).tobytes())
    assert dec.malformed_total == 2000


def test_speaker_rate_limits_and_never_overlaps():
    class Slow(PrintSpeech):
        def __init__(self):
            super().__init__()
            self.active = 0
            self.max_active = 0

        def say(self, text):
            self.active += 1
            self.max_active = max(self.max_active, self.active)
            time.sleep(0.05)
            super().say(text)
            self.active -= 1

    be = Slow()
    sp = Speaker(be, repeat_s=5.0)
    assert sp.say("the red ball")
    assert not sp.say("the red ball")  # same sentence within repeat_s
    assert not sp.say("the robot")  # a caption does not talk over the one being spoken
    assert sp.say("Look at me.", urgent=True)  # prompts queue behind it
    sp.wait_idle()
    assert not sp.say("Look at me.", urgent=True)  # within repeat_s
    assert sp.say("Look at me.", urgent=True, repeat=True)  # a trial's prompt is said every trial
    sp.wait_idle()
    assert be.spoken == ["the red ball", "Look at me.", "Look at me."]
    assert be.max_active == 1
    quiet = Speaker(PrintSpeech(), quiet=True)
    assert not quiet.say("anything")
    sp.close()
    quiet.close()


def test_script_loads_and_errors_name_the_field(tmp_path):
    s = load_script(EXAMPLE)
    assert [lv.name for lv in s.levels] == ["verbal", "colour_and_side", "eye_contact_first"]
    assert s.levels[2].eye_contact_first and s.cues == ("obj1", "obj2", "obj3")
    p = tmp_path / "bad.toml"
    p.write_text('[[levels]]\nprompt = "x"\n')
    with pytest.raises(TrialScriptError, match=r"bad\.toml: cues"):
        load_script(p)
    p.write_text('[[cues]]\ntarget = "obj1"\n[[levels]]\nname = "v"\n')
    with pytest.raises(TrialScriptError, match=r"levels\[0\]\.prompt: missing"):
        load_script(p)
    p.write_text('[[cues]]\ntarget = "obj1"\n[[levels]]\nprompt = "Look at the {colour} {thing}"\n')
    with pytest.raises(TrialScriptError, match=r"levels\[0\]\.prompt: unknown placeholder\(s\) \['thing'\]"):
        load_script(p)
    p.write_text("[[cues]\n")
    with pytest.raises(TrialScriptError, match="not valid TOML"):
        load_script(p)


def test_describe_uses_label_colour_and_the_childs_side():
    objs = {"obj1": {"object_id": "obj1", "label": "small red box", "centroid_mm": [0.0, 200.0, 30.0]},
            "obj2": {"object_id": "obj2", "label": "blue ball", "centroid_mm": [0.0, -150.0, 30.0]}}
    assert describe("obj1", objs) == {"label": "small red box", "colour": "red", "side": "left", "target": "obj1"}
    assert describe("blue ball", objs)["side"] == "right"
    assert describe("robot", objs)["target"] == "robot"
    objs["obj3"] = {"object_id": "obj3", "label": "red round object", "centroid_mm": [0.0, 0.0, 30.0]}
    objs["obj4"] = {"object_id": "obj4", "label": "teddy", "centroid_mm": [0.0, 0.0, 30.0]}
    objs["obj5"] = {"object_id": "obj5", "label": "", "centroid_mm": [0.0, 0.0, 30.0]}
    assert describe("obj3", objs)["colour"] == "red" and describe("obj3", objs)["side"] == "middle"
    assert describe("obj4", objs)["colour"] == "teddy"  # no colour word: the label stands in
    assert describe("obj5", objs)["label"] == "obj5"


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng not installed")
def test_espeak_writes_non_silent_wavs(tmp_path):
    be = make_backend("espeak", wav_dir=tmp_path)
    be.say("Look at the red ball.")
    wavs = sorted(tmp_path.glob("*.wav"))
    assert len(wavs) == 1
    with wave.open(str(wavs[0])) as w:
        frames = np.frombuffer(w.readframes(w.getnframes()), dtype=np.int16)
        assert w.getnframes() / w.getframerate() > 0.5
    assert np.sqrt(np.mean(frames.astype(float) ** 2)) > 300  # speech, not silence


def test_missing_espeak_falls_back_to_print(monkeypatch, caplog):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    be = make_backend("espeak")
    assert isinstance(be, PrintSpeech)
    assert "espeak-ng not found" in caplog.text
