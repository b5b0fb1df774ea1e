"""Entry point: `python -m services.policy --help`."""

from aba.service import service_main

from .service import PolicyService

main = service_main(PolicyService, "ABA visuomotor diffusion policy server.")

if __name__ == "__main__":
    raise SystemExit(main())
