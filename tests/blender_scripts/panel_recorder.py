"""A stand-in for a UILayout that records what a panel draws: the properties it shows and the
operators it offers, for the Blender scripts that check a panel's contents."""


class Recorder:
    def __init__(self, log: dict) -> None:
        self.log = log

    def prop(self, data, name, **_):
        self.log["props"].append(name)

    def operator(self, idname, **_):
        self.log["operators"].append(idname)
        return Recorder(self.log)  # the button's properties, which a panel may set

    def __getattr__(self, name):
        return lambda *args, **kwargs: Recorder(self.log)

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)


def draw_recorded(cls, context, log: dict) -> None:
    """Call the panel class ``cls``'s ``draw`` on a stand-in for its instance: every attribute the
    panel's own Python classes define (its settings lists, ``draw_settings``), a :class:`Recorder`
    as its layout. A registered Panel cannot be instantiated outside Blender's drawing."""
    package = cls.__module__.split(".")[0]  # the extension's own classes, not Blender's bases
    attributes = {}
    for base in reversed(cls.__mro__):
        if base.__module__.split(".")[0] == package:
            attributes |= {name: value for name, value in vars(base).items() if not name.startswith("__")}
    cls.draw(type("Panel", (), {**attributes, "layout": Recorder(log)})(), context)
