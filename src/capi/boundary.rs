//! What every C entry point goes through: errors and panics turned into a status and
//! the calling thread's message, and checks of the pointers the caller passes.

use std::cell::RefCell;
use std::ffi::CString;
use std::panic::{catch_unwind, AssertUnwindSafe};

use super::types::OtdriveStatus;
use crate::error::Error;

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// The calling thread's last message, valid until its next call into the library.
pub(super) fn last_error() -> *const std::ffi::c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

pub(super) fn set_last_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).expect("no NUL left");
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

pub(super) fn invalid(message: impl Into<String>) -> Error {
    Error::Input(message.into())
}

pub(super) fn status_of(e: &Error) -> OtdriveStatus {
    match e {
        Error::Input(_) | Error::Shape { .. } => OtdriveStatus::InvalidArgument,
        Error::Io(_) => OtdriveStatus::Io,
        Error::Config(_) | Error::Plan(_) => OtdriveStatus::Config,
        Error::NoAdapter(_) | Error::MissingFeature { .. } | Error::Gpu(_) => OtdriveStatus::Gpu,
        Error::Shader { .. } => OtdriveStatus::Gpu,
        Error::DeviceLost { .. } => OtdriveStatus::DeviceLost,
        Error::FrameTooLarge { .. } => OtdriveStatus::FrameTooLarge,
    }
}

/// Runs `f`, turning its error or panic into a status and the thread's message.
pub(super) fn guard(what: &str, f: impl FnOnce() -> crate::Result<()>) -> OtdriveStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => {
            set_last_error("");
            OtdriveStatus::Ok
        }
        Ok(Err(e)) => {
            set_last_error(&format!("{what}: {e}"));
            status_of(&e)
        }
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown");
            set_last_error(&format!(
                "{what}: internal error (a bug, please report): {why}"
            ));
            OtdriveStatus::Panic
        }
    }
}

pub(super) fn non_null<T>(p: *const T, what: &str) -> crate::Result<()> {
    match p.is_null() {
        true => Err(invalid(format!("{what} is NULL"))),
        false => Ok(()),
    }
}

/// # Safety
/// `out` must point to `len` writable elements (NULL is an error).
pub(super) unsafe fn out_slice<'a, T>(
    out: *mut T,
    len: usize,
    what: &str,
) -> crate::Result<&'a mut [T]> {
    non_null(out, what)?;
    Ok(std::slice::from_raw_parts_mut(out, len))
}
