#!/usr/bin/python3
"""A headless LinuxCNC display for the test against LinuxCNC (`test_linuxcnc.py`): LinuxCNC
starts it as `[DISPLAY] DISPLAY` with `-ini FILE`, and stops when it exits.

It runs under the system's Python with LinuxCNC's own `linuxcnc` module: resets the e-stop,
turns the machine on, homes, then (1) in world mode moves by MDI `G0` to every pose of the
job and reads the strut lengths genhexkins computed (`joint_actual_position`), and (2) in
joint mode jogs the joints to every set of strut lengths of the job and reads the pose
genhexkins' forward kinematics reports (`position`). The job and the result are JSON files
named by the environment (`STEWART_JAX_LINUXCNC_JOB`, `STEWART_JAX_LINUXCNC_RESULT`).
"""

import json
import os
import time
import traceback

import linuxcnc

TIMEOUT_S = 60.0


def main():
    job = json.load(open(os.environ["STEWART_JAX_LINUXCNC_JOB"]))
    result = {"poses": [], "joints": [], "errors": []}
    stat, command = linuxcnc.stat(), linuxcnc.command()

    def wait(condition, what):
        t0 = time.time()
        while time.time() - t0 < TIMEOUT_S:
            stat.poll()
            if condition():
                return
            time.sleep(0.02)
        raise RuntimeError(f"timed out waiting for {what}")

    def settled():
        return stat.inpos and stat.queue == 0 and stat.state == linuxcnc.RCS_DONE

    try:
        wait(lambda: True, "the first status")
        command.state(linuxcnc.STATE_ESTOP_RESET)
        command.wait_complete()
        command.state(linuxcnc.STATE_ON)
        command.wait_complete()
        wait(lambda: stat.task_state == linuxcnc.STATE_ON, "machine on")
        command.mode(linuxcnc.MODE_MANUAL)
        command.wait_complete()
        command.home(-1)
        command.wait_complete()
        wait(lambda: all(stat.homed[:6]), "homing")
        result["home_joints"] = list(stat.joint_actual_position[:6])
        result["home_position"] = list(stat.position[:6])
        command.teleop_enable(1)
        command.wait_complete()
        command.mode(linuxcnc.MODE_MDI)
        command.wait_complete()
        for pose in job["poses"]:
            x, y, z, a, b, c = pose
            command.mdi(f"G0 X{x:.15f} Y{y:.15f} Z{z:.15f} A{a:.15f} B{b:.15f} C{c:.15f}")
            command.wait_complete(TIMEOUT_S)
            wait(settled, f"the move to {pose}")
            time.sleep(0.05)
            stat.poll()
            result["poses"].append({"commanded": pose,
                                    "position": list(stat.position[:6]),
                                    "joints": list(stat.joint_actual_position[:6])})
        command.mode(linuxcnc.MODE_MANUAL)
        command.wait_complete()
        command.teleop_enable(0)
        command.wait_complete()
        wait(lambda: stat.motion_mode == linuxcnc.TRAJ_MODE_FREE, "joint mode")
        for target in job["joints"]:
            for j, length in enumerate(target):
                stat.poll()
                delta = length - stat.joint_actual_position[j]
                command.jog(linuxcnc.JOG_INCREMENT, True, j, job["jog_velocity"], delta)
                wait(lambda j=j, length=length: stat.joint[j]["inpos"] and abs(
                    stat.joint_actual_position[j] - length) < 1e-3, f"joint {j}")
            time.sleep(0.2)
            stat.poll()
            result["joints"].append({"target": target,
                                     "joints": list(stat.joint_actual_position[:6]),
                                     "position": list(stat.position[:6])})
    except Exception:
        result["errors"].append(traceback.format_exc())
    finally:
        with open(os.environ["STEWART_JAX_LINUXCNC_RESULT"], "w") as f:
            json.dump(result, f, indent=1)
        try:
            command.state(linuxcnc.STATE_OFF)
        except Exception:
            pass


if __name__ == "__main__":
    main()
