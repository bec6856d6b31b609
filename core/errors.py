"""The one error type a user can meet."""


class Doodle4DError(Exception):
    """A problem the user can fix (bad input, missing model, no GPU).

    The message is one sentence that says what is wrong and what to do; the panel and the batch CLI
    show it as it is, never a traceback.
    """
