"""Entry point: `python -m services.expert --help`."""

from aba.runtime.service import service_main

from .service import ExpertService, add_args, build

main = service_main(ExpertService, "ABA expert gateway (answers the robot's correspondence questions).", add_args=add_args, build=build)

if __name__ == "__main__":
    raise SystemExit(main())
