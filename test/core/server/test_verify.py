"""The verification record: the store's JSON dicts in and out, unchanged."""

from __future__ import annotations

import json

import numpy as np

from automerge_core.geometry import make_T, rot_z
from automerge_core.server.lcd import OverlapHypothesis
from automerge_core.server.registration import RegistrationResult
from automerge_core.server.verify import Candidate, Verification, verify_heaviest

T = make_T(rot_z(0.4), np.array([3.0, -2.0, 0.1]))


def test_a_stored_registration_loads_and_is_written_back_the_same():
    for stored in ({"T_a_b": T.tolist(), "fitness": 0.72, "rmse_m": 0.11, "accepted": True, "reason": ""},
                   {"T_a_b": T.tolist(), "fitness": 0.0, "rmse_m": None, "accepted": False,
                    "reason": "no sub-map geometry available"}):
        text = json.dumps(stored)  # as the store holds it
        v = Verification.from_dict(json.loads(text))
        np.testing.assert_array_equal(v.T_a_b, T)
        assert v.accepted is stored["accepted"] and v.reason == stored["reason"]
        assert (np.isnan(v.rmse_m) if stored["rmse_m"] is None else v.rmse_m == stored["rmse_m"])
        assert json.dumps(v.to_dict()) == text


def test_of_a_registration_result_is_what_its_stored_form_reads_back():
    res = RegistrationResult(T, T, 0.5, float("inf"), False, "too few valid pairs", [])
    v = Verification.of(res)
    back = Verification.from_dict(json.loads(json.dumps(v.to_dict())))
    assert json.dumps(back.to_dict()) == json.dumps(v.to_dict())
    assert v.to_dict()["rmse_m"] is None and np.isnan(v.rmse_m) and np.isnan(back.rmse_m)  # not finite: NaN


def test_a_candidate_without_verification_is_not_accepted_and_keeps_its_rough_transform():
    h = OverlapHypothesis("A", "B", "same", np.arange(3), np.arange(3), np.zeros(3), 10.0, 0.1, 3, np.zeros(3, int))
    rough = np.eye(4)
    pending = Candidate(h, rough, None)
    assert not pending.accepted and pending.T_a_b is rough
    done = Candidate(h, rough, Verification(T, 0.9, 0.05, True, ""))
    assert done.accepted and done.T_a_b is done.verification.T_a_b


def test_keyframe_set_holds_what_a_set_of_keys_holds():
    from automerge_core.server.verify import KeyframeSet

    rng = np.random.default_rng(0)
    keys = {(f"seg{int(s)}", int(i)) for s, i in zip(rng.integers(0, 5, 400), rng.integers(0, 3000, 400))}
    keys |= {("seg0", 0), ("seg0", 7), ("seg0", 8), ("seg9", 4095)}
    held = KeyframeSet(sorted(keys)[:100])
    for k in sorted(keys)[100:]:
        held.add(k)
    assert len(held) == len(keys)
    probes = keys | {(f"seg{int(s)}", int(i)) for s, i in zip(rng.integers(0, 12, 3000), rng.integers(-2, 9000, 3000))}
    assert {k for k in probes if k in held} == keys
    assert ("seg0", 1) not in held and ("other", 0) not in held and "seg0" not in held


def test_a_hypothesis_rough_fit_is_computed_once_and_is_the_fits_answer(monkeypatch) -> None:
    """The verifier keeps each hypothesis's rough fit while it is verified round after round
    (a city's thousands, at every update): an update with nothing new fits none again,
    and every candidate's T_rough is rough_transform's of its matches."""
    import automerge_core.server.verify as verify_mod
    from automerge_core.server.merge_server import MergeServer, ServerConfig
    from automerge_core.server.registration import rough_transform
    from automerge_core.testing.server_synth import interleaved_stream, scenario

    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return rough_transform(*args, **kwargs)

    monkeypatch.setattr(verify_mod, "rough_transform", counted)
    srv = MergeServer(ServerConfig())
    for kf in interleaved_stream(scenario(), seed=3):
        srv.add_keyframe(kf)
    srv.update()
    assert calls
    calls.clear()
    again = srv.update()
    assert not calls and again.overlaps
    for c in srv._verify_hypotheses():
        h = c.hypothesis
        A, B = srv._segments[h.seg_a], srv._segments[h.seg_b]
        T, _ = rough_transform(A.T[h.idx_a], B.T[h.idx_b], h.direction, srv.config.registration)
        assert np.array_equal(c.T_rough, T) and not c.T_rough.flags.writeable
    srv.close()


def _verify_all(hyps, cap, rejected=()):
    """verify_heaviest on hypotheses given heaviest first, every one accepted but those
    named: which were verified and which would be forgotten (all pairs settled)."""
    weights = [float(len(hyps) - k) for k in range(len(hyps))]
    verified = []

    def verify(h):
        verified.append((h.seg_a, h.seg_b))
        ok = (h.seg_a, h.seg_b) not in rejected
        return Candidate(h, T, Verification(T, 1.0 if ok else 0.0, 0.1, ok, "" if ok else "rejected"))

    candidates, forget = verify_heaviest(hyps, weights, verify, lambda h: True, cap)
    assert [(c.hypothesis.seg_a, c.hypothesis.seg_b) for c in candidates] == verified
    return verified, [(hyps[k].seg_a, hyps[k].seg_b) for k in forget]


def _hyp(a, b):
    return OverlapHypothesis(a, b, "same", np.arange(3), np.arange(3), np.zeros(3), 60.0, 0.1, 3, np.zeros(3, int))


def test_the_verify_cap_counts_the_segments_an_overlap_joins_not_only_the_overlaps():
    """A street driven again and again gives a pair of segments several overlaps. With a cap
    of 2, A's and B's two overlaps with each other fill their count; a third of the same pair
    is left out (and forgotten, all pairs settled), but A's first overlap with C is
    verified, since A is joined to one segment only. Once A and C are each joined to two
    others, an overlap between them is left out too."""
    hyps = [_hyp("A", "B"), _hyp("A", "B"), _hyp("A", "B"), _hyp("C", "D"), _hyp("C", "D"), _hyp("A", "C"),
            _hyp("A", "E"), _hyp("C", "E"), _hyp("A", "C")]
    verified, forgotten = _verify_all(hyps, cap=2)
    # the third A-B overlap: both hold 2, A-B is joined; the last A-C: A joins B, C (and E),
    # C joins D, A; C-E: C is full (D, A) but E holds nothing yet, so it is verified
    assert verified == [("A", "B"), ("A", "B"), ("C", "D"), ("C", "D"), ("A", "C"), ("A", "E"), ("C", "E")]
    assert forgotten == [("A", "B"), ("A", "C")]
    # without the cap everything is verified; a rejected overlap fills nothing
    assert len(_verify_all(hyps, cap=0)[0]) == len(hyps)
    twice = hyps[:6] + [_hyp("A", "C")]  # accepted, the first A-C makes the second one's pair joined
    assert _verify_all(twice, cap=2)[0].count(("A", "C")) == 1
    assert _verify_all(twice, cap=2, rejected={("A", "C")})[0].count(("A", "C")) == 2
