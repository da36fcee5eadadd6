"""(under construction)"""
from tasai import hookimpl  # noqa: F401
