"""Entry point: `python -m services.detector --help`."""

from aba.service import service_main

from .service import DetectorService

main = service_main(DetectorService, "ABA OOD detector over the ID embedding bank.")

if __name__ == "__main__":
    raise SystemExit(main())
