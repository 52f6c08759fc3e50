from companion.cli import main

if __name__ == "__main__":  # spawned child processes (companion.sim.recording) re-import this module
    raise SystemExit(main())
