"""The README's commands and its composition example stay true."""

import re
from pathlib import Path

import torch

README = Path(__file__).parent.parent / "README.md"
CI = Path(__file__).parent.parent / ".ci" / "run"


def code_blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


def test_ci_runs_the_readme_test_command():
    test_command = next(b for b in code_blocks("bash") if "pytest" in b).strip()
    assert test_command in CI.read_text()


def test_composition_example_trains(capsys):
    (example,) = code_blocks("python")
    assert len(example.strip().splitlines()) <= 41  # short enough to read at once
    namespace: dict = {}
    exec(compile(example, str(README), "exec"), namespace)
    losses = namespace["losses"]
    assert torch.isfinite(losses["loss_model_reco"])
    assert 0 < namespace["consistency"] < 1  # LogicConsistency scored the imagination
    printed = re.findall(r"^(\d+) \S+ \S+$", capsys.readouterr().out, flags=re.M)
    # 5 batches of 50 frames, 3 updates on each after the two seed batches: 9 steps of every
    # optimiser (the transition one too: DMWMLoss has the actor, so the imagination feedback),
    # and each reported
    assert printed == ["2"] * 3 + ["3"] * 3 + ["4"] * 3
    optimizers = dict(namespace["model_optim"].optimizers)
    optimizers |= {"actor": namespace["actor_optim"], "value": namespace["value_optim"]}
    for name, optimizer in optimizers.items():
        steps = [float(s["step"]) for s in optimizer.state.values()]
        assert steps and set(steps) == {9.0}, name


def test_readme_main_command_names_the_example():
    main_command = next(b for b in code_blocks("bash") if "dreamer_dmwm.py" in b)
    script = re.search(r"python (\S+\.py)", main_command).group(1)
    assert (README.parent / script).exists()
