"""Typed errors a caller formats: a bad setting names the setting, and the caller says how it is spelled.

A library message that names a setting (``precision must be a factor rho > 1``) reads as the library's
keyword; the CLI spells the same setting as a flag (``--precision``). :class:`SettingError` keeps the
message as a template over the settings' names, so each caller renders it in its own terms.

Example:
    >>> e = SettingError("{certify_below} must be in (0, 1), got 2.0", "certify_below")
    >>> str(e), e.render(lambda name: "--" + name.replace("_", "-"))
    ('certify_below must be in (0, 1), got 2.0', '--certify-below must be in (0, 1), got 2.0')

"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["SettingError"]


class SettingError(ValueError):
    """A bad value (or combination) of named settings: ``template`` names each as ``{name}``."""

    def __init__(self, template: str, *settings: str) -> None:
        self.template, self.settings = template, settings
        super().__init__(self.render(str))

    def render(self, spell: Callable[[str], str]) -> str:
        """The message with each setting spelled by ``spell`` (e.g. as a command-line flag)."""
        text = self.template
        for name in self.settings:  # not str.format: the values quoted in the message may hold braces
            text = text.replace("{" + name + "}", spell(name))
        return text
