"""Entry point: `python -m services.sim --help`."""

from aba_runtime.process import service_main

from .service import SimService, add_args, build

main = service_main(SimService, "ABA Franka Panda MuJoCo simulator.", add_args=add_args, build=build)

if __name__ == "__main__":
    raise SystemExit(main())
