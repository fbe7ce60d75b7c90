"""Which frames a piece of the map holds (issue 11's "frames 29-31 apart" report).

A user's 40-frame `sidelap` survey at 30 % side overlap ended in 4 pieces; `gapmap run` printed the piece of
the two motion-blurred frames 29 and 31 (linked to each other, to no sharp frame) as "frames 29-31 (2)", which
reads as a run holding frame 30. Frame 30 is in the main piece (matched to 28 and 32 at 35 % overlap): the
report now lists every frame of a piece and the summary prints a piece that skips frames frame by frame.
"""

import csv
import json

from gapmap._cli import main
from gapmap._mapper import piece_frames
from gapmap.simulate import simulate_survey


def test_piece_frames_words():
    assert piece_frames({"frames": [29, 31], "members": [29, 31]}) == "29, 31"
    assert piece_frames({"frames": [29, 31], "members": [29, 30, 31]}) == "29-31"
    assert piece_frames({"frames": [5, 5], "members": [5]}) == "5"
    assert piece_frames({"frames": [3, 9]}) == "3-9"  # a report written before members: as it was
    assert piece_frames({"frames": [0, 20], "members": list(range(0, 21, 2))}, most=3) == "0, 2, 4, ..."


def test_sidelap_40_frames_blurred_piece_is_29_and_31(tmp_path, capsys):
    """The user's run (`gapmap simulate side --preset sidelap --frames 40 --side-overlap 0.3`, then `gapmap run`):
    every frame the simulator did not ruin is in frame 0's piece, frame 30 included; the piece apart from it of
    frames 29 and 31 (both blurred) is reported as those two frames, not as 29-31."""
    meta = simulate_survey(tmp_path / "side", preset="sidelap", n_frames=40, side_overlap=0.3, seed=0)
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    assert {29, 31} <= ruined and 30 not in ruined
    capsys.readouterr()
    assert main(["run", str(tmp_path / "side" / "images"), "--out", str(tmp_path / "run"), "--no-pictures"]) == 0
    cap = capsys.readouterr()
    out = cap.out + cap.err  # the summary goes to stderr
    with open(tmp_path / "run" / "trajectory.csv") as f:
        comp = {int(r["frame"]): int(r["component"]) for r in csv.DictReader(f)}
    assert all(comp[k] == 0 for k in comp if k not in ruined)  # one piece of the unruined frames
    assert comp[30] == 0
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    pieces = {tuple(p["members"]): p for p in rep["unattached"]}
    assert all(set(m) <= ruined for m in pieces)
    assert all(p["size"] == len(m) and p["frames"] == [m[0], m[-1]] for m, p in pieces.items())
    assert (29, 31) in pieces  # the two blurred frames matched each other only
    assert "frames 29, 31 (2) apart" in out and "29-31" not in out
