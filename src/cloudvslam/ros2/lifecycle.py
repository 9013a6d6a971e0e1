"""The localizer as a ROS 2 managed node (``rclpy.lifecycle``), for Nav2's lifecycle manager.

The node's state services (``~/change_state``, ``~/get_state``, ...) drive the steps of
``ros.common.run.ManagedSteps``: configure loads the map and starts the backend, activate
subscribes, deactivate unsubscribes (nothing more is published), cleanup stops the backend and
frees the map, shutdown ends the process. A step that fails (a missing database, a backend that
does not start) logs its one-line error and fails the transition, as Nav2 expects; the node
stays in its previous state.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from cloudvslam.errors import CloudVslamError
from cloudvslam.ros2.rclpy_imports import (
    LifecycleNode,
    LifecycleState,
    ManagedEntity,
    Node,
    TransitionCallbackReturn,
)

logger = logging.getLogger(__name__)


class _Steps(ManagedEntity):
    """The steps as an rclpy managed entity: each transition calls its step."""

    def __init__(self, steps) -> None:
        self.steps = steps

    def _run(self, name: str, step: Callable[[], None]) -> TransitionCallbackReturn:
        try:
            step()
        except CloudVslamError as error:
            logger.error("%s failed: %s", name, error)
            return TransitionCallbackReturn.FAILURE
        except Exception:  # a bug fails the transition; the node keeps its state machine
            logger.exception("%s failed", name)
            return TransitionCallbackReturn.ERROR
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run("configure", self.steps.configure)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run("activate", self.steps.activate)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run("deactivate", self.steps.deactivate)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run("cleanup", self.steps.cleanup)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run("shutdown", self.steps.shutdown)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        # Back to unconfigured: free what was made.
        return self._run("error recovery", self.steps.cleanup)


def manage(node: Node, steps) -> None:
    """Let ``node``'s transitions drive ``steps``."""
    if not isinstance(node, LifecycleNode):
        raise CloudVslamError("a managed localizer needs a lifecycle node")
    node.add_managed_entity(_Steps(steps))
