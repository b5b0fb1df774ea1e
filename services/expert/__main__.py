"""Entry point: `python -m services.expert --help`."""

from aba.service import service_main

from .service import ExpertService

main = service_main(ExpertService, "ABA expert gateway (answers the robot's correspondence questions).")

if __name__ == "__main__":
    raise SystemExit(main())
