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
