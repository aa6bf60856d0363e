"""The reliability campaign behind `cdpr faults`: every safety trigger injected on the lockstep rig at
three moments of a stride (`matrix`, `campaign`, `measure`, `report`), frame and log fuzzing (`fuzz`)
and a real-time soak of the threaded demo rig (`soak`). docs/reliability.md has the table and what
each column means."""
