"""A Flower Grid without a Flower runtime: it hands each message to the modfl ClientApp's handler in-process.

Each node has its own `Context` (as Flower keeps one per node), replies come back in reverse id order (so the loop's
reordering is exercised), and every record crosses a real `.npy` byte round trip in `wire`, so the adapter is tested
without Ray. `serialize=True`: every message's content also goes through Flower's own wire form both ways (deflated
to the object contents a SuperLink stores and forwards, inflated again), names and all.
"""

from types import SimpleNamespace

from flwr.app import Context, RecordDict
from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects
from flwr.supercore.inflatable.inflatable_utils import inflate_object_from_contents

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

    def get_node_ids(self):
        return list(self.contexts)

    def create_message(self, content, message_type, dst_node_id, group_id, ttl=None):
        return SimpleNamespace(content=content, metadata=SimpleNamespace(dst_node_id=dst_node_id,
                                                                         message_type=message_type,
                                                                         group_id=group_id))

    def send_and_receive(self, messages, timeout=None):
        messages = list(messages)
        self.sent += messages
        out = []
        for m in reversed(messages):
            node = m.metadata.dst_node_id
            try:
                content = handle(m.metadata.message_type, self._wire(m.content), self.contexts[node])
                content, error = self._wire(content), None
            except Exception as e:  # noqa: BLE001 - Flower turns a ClientApp's exception into an error reply
                content, error = None, SimpleNamespace(code=1, reason=f"{type(e)}:<'{e}'>")
            out.append(SimpleNamespace(content=content, error=error, has_error=lambda e=error: e is not None,
                                       metadata=SimpleNamespace(src_node_id=node)))
        return out

    def _wire(self, content: RecordDict) -> RecordDict:
        if not self.serialize:
            return content
        objects = {oid: obj.deflate() for oid, obj in get_all_nested_objects(content).items()}
        return inflate_object_from_contents(content.object_id, objects)
