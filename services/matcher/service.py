"""The matcher service's Zenoh adapter (functional-correspondence matcher worker).

It announces liveliness and answers status queries; its keys are listed in proto/KEYS.md.
"""

from aba.service import Service


class MatcherService(Service):
    name = "matcher"
