"""What the Blender scripts share: calling an operator that may refuse."""


def attempt(fn) -> str:
    """Call ``fn`` (a ``bpy.ops`` call); the message of its refusal, or "" when it ran."""
    try:
        fn()
    except RuntimeError as exc:  # how bpy.ops surfaces a failed poll or an operator's ERROR report
        return str(exc)
    return ""
