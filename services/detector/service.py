"""The detector service's Zenoh adapter (OOD detector over the ID embedding bank).

It announces liveliness and answers status queries; its keys are listed in proto/KEYS.md.
"""

from aba.service import Service


class DetectorService(Service):
    name = "detector"
