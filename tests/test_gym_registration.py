"""``import sr_mav`` registers ``SRMav-v0`` as the README and docs/rl.md say, without importing gymnasium.

Each case runs in a fresh interpreter, doing exactly what the docs show, because what is under test is the
import order of a new process (this test process has imported gymnasium long ago).
"""

import subprocess
import sys
import textwrap

MAKE = ("e = gym.make('SRMav-v0'); obs, _ = e.reset(seed=0); "
        "print(e.spec.id, type(e.unwrapped).__name__, obs.shape)")


def run(code: str = "", script: str = "", timeout: float = 120) -> str:
    """The stdout of a fresh ``python -c code`` (or ``python script``), which must exit 0."""
    argv = [script] if script else ["-c", code]
    out = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_import_sr_mav_then_gymnasium_makes_the_env():
    assert run(f"import sr_mav; import gymnasium as gym; {MAKE}") == "SRMav-v0 SRMavEnv (12,)"


def test_import_gymnasium_then_sr_mav_makes_the_env():
    assert run(f"import gymnasium as gym; import sr_mav; {MAKE}") == "SRMav-v0 SRMavEnv (12,)"


def test_module_qualified_id_needs_no_prior_import():
    code = ("import sys, gymnasium as gym; assert 'sr_mav' not in sys.modules; "
            "e = gym.make('sr_mav:SRMav-v0'); print(e.spec.id, type(e.unwrapped).__name__)")
    assert run(code) == "SRMav-v0 SRMavEnv"


def test_without_import_sr_mav_the_id_is_unknown():
    """The control case: the registration above comes from ``import sr_mav``, not from gymnasium."""
    out = subprocess.run([sys.executable, "-c", "import gymnasium as gym; gym.make('SRMav-v0')"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "Environment `SRMav` doesn't exist" in out.stderr


def test_import_sr_mav_does_not_import_gymnasium():
    code = ("import sys, sr_mav; print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('gymnasium', 'torch', 'stable_baselines3') or m.startswith('sr_mav.')))")
    assert run(code) == "[]"


def test_the_hook_leaves_once_gymnasium_is_imported():
    code = ("import sys, sr_mav; hooks = lambda: [f for f in sys.meta_path if type(f).__name__ == "
            "'_GymRegistrationHook']; n = len(hooks()); import gymnasium; "
            "print(n, len(hooks()), 'SRMav-v0' in gymnasium.registry, 'sr_mav.rl' in sys.modules)")
    assert run(code) == "1 0 True False"


def test_subproc_vec_env_workers_that_import_sr_mav_make_the_env(tmp_path):
    """The pattern of a training script: workers started by "spawn" run the script's ``import sr_mav``."""
    script = tmp_path / "train_vec.py"
    script.write_text(textwrap.dedent("""\
        import numpy as np
        import gymnasium as gym
        import sr_mav  # registers SRMav-v0, in this process and in every worker


        def make_env():
            return gym.make("SRMav-v0")


        if __name__ == "__main__":
            from stable_baselines3.common.vec_env import SubprocVecEnv

            env = SubprocVecEnv([make_env, make_env], start_method="spawn")
            env.seed(0)
            obs = env.reset()
            obs, reward, done, info = env.step(np.zeros((2, 1), dtype=np.float32))
            print(env.num_envs, obs.shape, reward.shape)
            env.close()
        """))
    assert run(script=str(script), timeout=240) == "2 (2, 12) (2,)"
