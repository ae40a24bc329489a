"""A Flower Grid without a Flower runtime: it hands each message to the modfl ClientApp's handler in-process.

Each node has its own `Context` (as Flower keeps one per node), replies come back in reverse id order (so the loop's
reordering is exercised), and every record crosses a real `.npy` byte round trip in `wire`, so the adapter is tested
without Ray. Nodes in `silent` get their messages but never answer (a node that is gone); those in `hold` answer only
when `release(node)` is called (a late node: its replies come after its phase closed); `offline(node)` makes every
message waiting for that node come back as Flower's "node unavailable" error, as a SuperLink does when a node's
heartbeat stops, until `online(node)`. `serialize=True`: every message's content also goes through Flower's own wire form both ways (deflated
to the object contents a SuperLink stores and forwards, inflated again), names and all.
"""

from types import SimpleNamespace

from flwr.app import Context, RecordDict
from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects
from flwr.supercore.inflatable.inflatable_utils import inflate_object_from_contents

from modfl.engines.flower import client_app
from modfl.engines.flower.client_app import handle


class FakeGrid:
    def __init__(self, n, node_config=None, first_id=7000, serialize=False):
        self.serialize = serialize
        self.contexts = {first_id + i: Context(run_id=1, node_id=first_id + i,
                                               node_config={"partition-id": i, "num-partitions": n,
                                                            **(node_config or {}).get(i, {})},
                                               state=RecordDict(), run_config={})
                         for i in range(n)}
        self.sent = []
        self.silent, self.hold, self.down = set(), set(), set()
        self._held: dict[int, list] = {}        # node -> messages it will answer on release
        self._replies: dict[str, object] = {}   # message id -> reply
        self._lost: dict[str, object] = {}      # message id -> its "node unavailable" error (never consumed)
        self._count = 0

    def get_node_ids(self):
        return [n for n in self.contexts if n not in self.down]

    def create_message(self, content, message_type, dst_node_id, group_id, ttl=None):
        self._count += 1
        return SimpleNamespace(content=content, metadata=SimpleNamespace(dst_node_id=dst_node_id,
                                                                         message_type=message_type,
                                                                         group_id=group_id,
                                                                         message_id=f"m{self._count}"))

    def _answer(self, m):
        node = m.metadata.dst_node_id
        try:
            content = handle(m.metadata.message_type, self._wire(m.content), self.contexts[node])
            content, error = self._wire(content), None
        except Exception as e:  # noqa: BLE001 - Flower turns a ClientApp's exception into an error reply
            content, error = None, SimpleNamespace(code=1, reason=f"{type(e)}:<'{e}'>")
        return self._reply(m, node, content, error)

    @staticmethod
    def _reply(m, src, content, error):
        return SimpleNamespace(content=content, error=error, has_error=lambda e=error: e is not None,
                               metadata=SimpleNamespace(src_node_id=src, reply_to_message_id=m.metadata.message_id))

    def push_messages(self, messages):
        messages = list(messages)
        self.sent += messages
        for m in reversed(messages):
            node = m.metadata.dst_node_id
            if node in self.silent:
                continue
            if node in self.hold or node in self.down:
                self._held.setdefault(node, []).append(m)
                continue
            self._replies[m.metadata.message_id] = self._answer(m)
        return [m.metadata.message_id for m in messages]

    def pull_messages(self, message_ids):
        ids = list(message_ids)
        return ([self._lost[i] for i in ids if i in self._lost]
                + [self._replies.pop(i) for i in ids if i in self._replies])

    def send_and_receive(self, messages, timeout=None):
        ids = self.push_messages(messages)
        return self.pull_messages(ids)

    def release(self, node):
        """A held node answers its messages now (late, if their phase closed)."""
        self.hold.discard(node)
        for m in self._held.pop(node, []):
            self._replies[m.metadata.message_id] = self._answer(m)

    def offline(self, node):
        """The node's heartbeat stops: what it was sent is lost (Flower's NODE_UNAVAILABLE error replies). As a
        SuperLink does, the error stays the message's reply: every later pull of that message id gets it again."""
        self.down.add(node)
        for m in self._held.pop(node, []):
            self._lost[m.metadata.message_id] = self._reply(
                m, 0, None, SimpleNamespace(code=5, reason="Error: Node Unavailable"))

    def online(self, node):
        self.down.discard(node)

    def lose_reply(self, m):
        """The node answered `m`, but its reply never reached the SuperLink (the node died first): the message is
        reported lost ("node unavailable"), as a SuperLink does once the node's heartbeat stopped."""
        self._replies.pop(m.metadata.message_id, None)
        self._lost[m.metadata.message_id] = self._reply(m, 0, None,
                                                        SimpleNamespace(code=5, reason="Error: Node Unavailable"))

    def restart(self, node):
        """The node's SuperNode is restarted: a fresh Context (Flower keeps nothing of it), no node built yet."""
        ctx = self.contexts[node]
        self.contexts[node] = Context(run_id=1, node_id=node, node_config=ctx.node_config, state=RecordDict(),
                                      run_config={})
        client_app._NODES.clear()

    def _wire(self, content: RecordDict) -> RecordDict:
        if not self.serialize:
            return content
        objects = {oid: obj.deflate() for oid, obj in get_all_nested_objects(content).items()}
        return inflate_object_from_contents(content.object_id, objects)
