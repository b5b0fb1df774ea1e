"""ABA around LeRobot (0.4.4): its ``LeRobotDataset`` format and its ``DiffusionPolicy``.

LeRobot lives in an environment of its own (``make lerobot-env`` → ``.venv-lerobot``; LeRobot 0.4.4
pins ``torch<2.11`` and ``diffusers<0.36``, older than this project's), so these modules import
``lerobot`` and run there; the project's own environment reaches them through
:mod:`.environment`, which runs ``python -m services.policy.lerobot …`` in it.

* :mod:`.dataset`: the zarr replay buffer ⇄ a ``LeRobotDataset`` (LeRobot's own writer and loader);
* :mod:`.training`: LeRobot's ``lerobot-train`` on such a dataset, then the ABA checkpoint folder;
* :mod:`.policy`: a LeRobot policy folder behind the policy contract (docs/policy-contract.md):
  ``encode`` is the policy's global conditioning per step, ``act_from_embeddings`` its
  conditional sampling from a given conditioning.
"""

LEROBOT_VERSION = "0.4.4"

#: ``<ckpt>/lerobot/``: LeRobot's policy folder (as its ``save_pretrained`` wrote it) inside an
#: ABA checkpoint folder, and its weights file
LEROBOT_SUBDIR = "lerobot"
LEROBOT_MODEL = "model.safetensors"

#: the LeRobot feature of each camera and of proprioception (LeRobot's own key names)
IMAGE_KEY = "observation.images.{cam}"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
#: ABA's extras in a LeRobotDataset: each camera's semantic label ids (what re-renders masks for
#: the matcher's indexes); not ``observation.*``, so no LeRobot policy takes them as an input
SEG_KEY = "aba.seg_{cam}"
#: the replay buffer's root attributes (task, labels, each episode's condition, object, seed…),
#: kept beside LeRobot's own metadata so an import rebuilds the buffer exactly
ABA_META_FILE = "meta/aba.json"
