"""The certificate model: the document (:mod:`.document`), the proof file's format as data
(:mod:`.format`) and the published JSON Schema of a certificate (:mod:`.schema`,
``certificate.schema.json``). Data only: nothing here computes a bound."""

from certify.certificate.document import (SCHEMA_VERSION, Certificate, CertificateError, Evidence, Figure, Name,
                                          load_certificate, proof_path)

__all__ = ["SCHEMA_VERSION", "Certificate", "CertificateError", "Evidence", "Figure", "Name", "load_certificate", "proof_path"]
