"""Entry point: `python -m services.sim --help`."""

from aba.service import service_main

from .service import SimService

main = service_main(SimService, "ABA Franka Panda MuJoCo simulator.")

if __name__ == "__main__":
    raise SystemExit(main())
