"""Task registry. Importing this package registers every task module listed here."""
from sril_trl.envs.tasks.base import TASKS, Task, get_task, register_task  # noqa: F401
from sril_trl.envs.tasks import act_tasks  # noqa: F401  (registers transfer_cube, bimanual_insertion)
from sril_trl.envs.tasks import extraction, restore, stack  # noqa: F401  (the paper's other four tasks)
from sril_trl.envs.tasks import conveyor  # noqa: F401  (conveyor_handover: latency decides success)

__all__ = ["TASKS", "Task", "get_task", "register_task"]
