"""PTP code tables (ISO 15740:2013 / PIMA 15740:2000, and vendor extensions).

Public facts; checked against libgphoto2's ``camlibs/ptp2/ptp.h`` (Marcus Meissner et al.)
and the PIMA 15740 tables.

Objects
-------
ContainerType, DataType, OperationCode, ResponseCode, EventCode, DevicePropCode,
ObjectFormat, VendorExtension, CanonOperation, CanonProp, CanonEvent, NikonOperation,
NikonProp, PtpIpPacket, UsbClassRequest; ``op_name``, ``response_name``,
``format_name``.
"""

from __future__ import annotations

from enum import IntEnum


class ContainerType(IntEnum):
    """Generic container types (PIMA 15740 D.7.1, USB Still Image class)."""
    COMMAND = 1
    DATA = 2
    RESPONSE = 3
    EVENT = 4


class DataType(IntEnum):
    """DevicePropDesc data type codes (PIMA 15740 5.3)."""
    UNDEF = 0x0000
    INT8 = 0x0001
    UINT8 = 0x0002
    INT16 = 0x0003
    UINT16 = 0x0004
    INT32 = 0x0005
    UINT32 = 0x0006
    INT64 = 0x0007
    UINT64 = 0x0008
    INT128 = 0x0009
    UINT128 = 0x000A
    AINT8 = 0x4001
    AUINT8 = 0x4002
    AINT16 = 0x4003
    AUINT16 = 0x4004
    AINT32 = 0x4005
    AUINT32 = 0x4006
    AINT64 = 0x4007
    AUINT64 = 0x4008
    AINT128 = 0x4009
    AUINT128 = 0x400A
    STR = 0xFFFF


class OperationCode(IntEnum):
    """Standard operation codes (PIMA 15740 10.4, ISO 15740:2013 adds 0x101D-0x1025)."""
    Undefined = 0x1000
    GetDeviceInfo = 0x1001
    OpenSession = 0x1002
    CloseSession = 0x1003
    GetStorageIDs = 0x1004
    GetStorageInfo = 0x1005
    GetNumObjects = 0x1006
    GetObjectHandles = 0x1007
    GetObjectInfo = 0x1008
    GetObject = 0x1009
    GetThumb = 0x100A
    DeleteObject = 0x100B
    SendObjectInfo = 0x100C
    SendObject = 0x100D
    InitiateCapture = 0x100E
    FormatStore = 0x100F
    ResetDevice = 0x1010
    SelfTest = 0x1011
    SetObjectProtection = 0x1012
    PowerDown = 0x1013
    GetDevicePropDesc = 0x1014
    GetDevicePropValue = 0x1015
    SetDevicePropValue = 0x1016
    ResetDevicePropValue = 0x1017
    TerminateOpenCapture = 0x1018
    MoveObject = 0x1019
    CopyObject = 0x101A
    GetPartialObject = 0x101B
    InitiateOpenCapture = 0x101C
    StartEnumHandles = 0x101D
    EnumHandles = 0x101E
    StopEnumHandles = 0x101F
    GetVendorExtensionMaps = 0x1020
    GetVendorDeviceInfo = 0x1021
    GetResizedImageObject = 0x1022
    GetFilesystemManifest = 0x1023
    GetStreamInfo = 0x1024
    GetStream = 0x1025


class ResponseCode(IntEnum):
    """Response codes (PIMA 15740 11, ISO 15740:2013 to 0x2024)."""
    Undefined = 0x2000
    OK = 0x2001
    GeneralError = 0x2002
    SessionNotOpen = 0x2003
    InvalidTransactionID = 0x2004
    OperationNotSupported = 0x2005
    ParameterNotSupported = 0x2006
    IncompleteTransfer = 0x2007
    InvalidStorageId = 0x2008
    InvalidObjectHandle = 0x2009
    DevicePropNotSupported = 0x200A
    InvalidObjectFormatCode = 0x200B
    StoreFull = 0x200C
    ObjectWriteProtected = 0x200D
    StoreReadOnly = 0x200E
    AccessDenied = 0x200F
    NoThumbnailPresent = 0x2010
    SelfTestFailed = 0x2011
    PartialDeletion = 0x2012
    StoreNotAvailable = 0x2013
    SpecificationByFormatUnsupported = 0x2014
    NoValidObjectInfo = 0x2015
    InvalidCodeFormat = 0x2016
    UnknownVendorCode = 0x2017
    CaptureAlreadyTerminated = 0x2018
    DeviceBusy = 0x2019
    InvalidParentObject = 0x201A
    InvalidDevicePropFormat = 0x201B
    InvalidDevicePropValue = 0x201C
    InvalidParameter = 0x201D
    SessionAlreadyOpened = 0x201E
    TransactionCancelled = 0x201F
    SpecificationOfDestinationUnsupported = 0x2020
    InvalidEnumHandle = 0x2021
    NoStreamEnabled = 0x2022
    InvalidDataSet = 0x2023


class EventCode(IntEnum):
    """Event codes (PIMA 15740 12)."""
    Undefined = 0x4000
    CancelTransaction = 0x4001
    ObjectAdded = 0x4002
    ObjectRemoved = 0x4003
    StoreAdded = 0x4004
    StoreRemoved = 0x4005
    DevicePropChanged = 0x4006
    ObjectInfoChanged = 0x4007
    DeviceInfoChanged = 0x4008
    RequestObjectTransfer = 0x4009
    StoreFull = 0x400A
    DeviceReset = 0x400B
    StorageInfoChanged = 0x400C
    CaptureComplete = 0x400D
    UnreportedStatus = 0x400E


class DevicePropCode(IntEnum):
    """Standard device property codes (PIMA 15740 13)."""
    Undefined = 0x5000
    BatteryLevel = 0x5001
    FunctionalMode = 0x5002
    ImageSize = 0x5003
    CompressionSetting = 0x5004
    WhiteBalance = 0x5005
    RGBGain = 0x5006
    FNumber = 0x5007            # UINT16, f-number × 100
    FocalLength = 0x5008
    FocusDistance = 0x5009
    FocusMode = 0x500A
    ExposureMeteringMode = 0x500B
    FlashMode = 0x500C
    ExposureTime = 0x500D       # UINT32, units of 1/10000 s
    ExposureProgramMode = 0x500E  # UINT16, 1 = manual
    ExposureIndex = 0x500F      # UINT16, ISO
    ExposureBiasCompensation = 0x5010
    DateTime = 0x5011           # STR "YYYYMMDDThhmmss[.s]"
    CaptureDelay = 0x5012
    StillCaptureMode = 0x5013   # UINT16, 1 = normal (single)
    Contrast = 0x5014
    Sharpness = 0x5015
    DigitalZoom = 0x5016
    EffectMode = 0x5017
    BurstNumber = 0x5018
    BurstInterval = 0x5019
    TimelapseNumber = 0x501A
    TimelapseInterval = 0x501B
    FocusMeteringMode = 0x501C
    UploadURL = 0x501D
    Artist = 0x501E
    CopyrightInfo = 0x501F


class ExposureProgramMode(IntEnum):
    Manual = 0x0001
    Automatic = 0x0002
    AperturePriority = 0x0003
    ShutterPriority = 0x0004
    ProgramCreative = 0x0005
    ProgramAction = 0x0006
    Portrait = 0x0007


class StillCaptureMode(IntEnum):
    Normal = 0x0001
    Burst = 0x0002
    Timelapse = 0x0003


class ObjectFormat(IntEnum):
    """Object format codes (PIMA 15740 6.2; DNG from PTP 1.1)."""
    Undefined = 0x3000
    Association = 0x3001
    Script = 0x3002
    Executable = 0x3003
    Text = 0x3004
    HTML = 0x3005
    DPOF = 0x3006
    AIFF = 0x3007
    WAV = 0x3008
    MP3 = 0x3009
    AVI = 0x300A
    MPEG = 0x300B
    ASF = 0x300C
    UndefinedImage = 0x3800
    EXIF_JPEG = 0x3801
    TIFF_EP = 0x3802
    FlashPix = 0x3803
    BMP = 0x3804
    CIFF = 0x3805
    GIF = 0x3807
    JFIF = 0x3808
    PCD = 0x3809
    PICT = 0x380A
    PNG = 0x380B
    TIFF = 0x380D
    TIFF_IT = 0x380E
    JP2 = 0x380F
    JPX = 0x3810
    DNG = 0x3811
    CANON_CRW = 0xB101
    CANON_CR2 = 0xB103        # libgphoto2: PTP_OFC_CANON_CRW3
    CANON_CR3 = 0xB108


#: file extensions for our own safe names (never the camera's file name)
FORMAT_EXTENSIONS = {
    ObjectFormat.DNG: "dng", ObjectFormat.EXIF_JPEG: "jpg", ObjectFormat.JFIF: "jpg",
    ObjectFormat.TIFF: "tif", ObjectFormat.TIFF_EP: "tif", ObjectFormat.CANON_CR2: "cr2",
    ObjectFormat.CANON_CR3: "cr3", ObjectFormat.CANON_CRW: "crw", ObjectFormat.PNG: "png",
}


class VendorExtension(IntEnum):
    """DeviceInfo.VendorExtensionID values (PIMA 15740 / libgphoto2 PTP_VENDOR_*)."""
    EastmanKodak = 0x00000001
    SeikoEpson = 0x00000002
    Agilent = 0x00000003
    Polaroid = 0x00000004
    AgfaGevaert = 0x00000005
    Microsoft = 0x00000006
    Equinox = 0x00000007
    ViewQuest = 0x00000008
    STMicroelectronics = 0x00000009
    Nikon = 0x0000000A
    Canon = 0x0000000B
    FotoNation = 0x0000000C
    Pentax = 0x0000000D
    Fuji = 0x0000000E
    Sony = 0x00000011
    Samsung = 0x0000001A
    Parrot = 0x0000001B
    Panasonic = 0x0000001C


class CanonOperation(IntEnum):
    """Canon EOS operation codes (libgphoto2 PTP_OC_CANON_EOS_*)."""
    GetStorageIDs = 0x9101
    GetStorageInfo = 0x9102
    GetObjectInfo = 0x9103
    GetObject = 0x9104
    DeleteObject = 0x9105
    FormatStore = 0x9106
    GetPartialObject = 0x9107      # params: handle, offset, size
    GetDeviceInfoEx = 0x9108
    GetObjectInfoEx = 0x9109
    GetThumbEx = 0x910A
    SendPartialObject = 0x910B
    SetObjectAttributes = 0x910C
    GetObjectTime = 0x910D
    SetObjectTime = 0x910E
    RemoteRelease = 0x910F         # no params, no data
    SetDevicePropValueEx = 0x9110  # data: u32 size, u32 prop, value
    GetRemoteMode = 0x9113
    SetRemoteMode = 0x9114         # 1 param
    SetEventMode = 0x9115          # 1 param
    GetEvent = 0x9116              # data in: records (u32 size, u32 type, …) to (8, 0)
    TransferComplete = 0x9117
    CancelTransfer = 0x9118
    ResetTransfer = 0x9119
    PCHDDCapacity = 0x911A
    SetUILock = 0x911B
    ResetUILock = 0x911C
    KeepDeviceOn = 0x911D
    BulbStart = 0x9125
    BulbEnd = 0x9126
    RequestDevicePropValue = 0x9127
    RemoteReleaseOn = 0x9128
    RemoteReleaseOff = 0x9129


class CanonProp(IntEnum):
    """Canon EOS device property codes (libgphoto2 PTP_DPC_CANON_EOS_*)."""
    Aperture = 0xD101
    ShutterSpeed = 0xD102
    ISOSpeed = 0xD103
    ExpCompensation = 0xD104
    AutoExposureMode = 0xD105
    DriveMode = 0xD106
    MeteringMode = 0xD107


class CanonEvent(IntEnum):
    """Canon EOS GetEvent record types (libgphoto2 PTP_EC_CANON_EOS_*)."""
    RequestGetEvent = 0xC101
    ObjectAddedEx = 0xC181
    ObjectRemoved = 0xC182
    RequestGetObjectInfoEx = 0xC183
    StorageStatusChanged = 0xC184
    StorageInfoChanged = 0xC185
    RequestObjectTransfer = 0xC186
    ObjectInfoChangedEx = 0xC187
    ObjectContentChanged = 0xC188
    PropValueChanged = 0xC189
    AvailListChanged = 0xC18A
    CameraStatusChanged = 0xC18B
    WillSoonShutdown = 0xC18D
    ShutdownTimerUpdated = 0xC18E
    RequestCancelTransfer = 0xC18F
    StoreAdded = 0xC192
    StoreRemoved = 0xC193


class NikonOperation(IntEnum):
    """Nikon operation codes (libgphoto2 PTP_OC_NIKON_*)."""
    GetProfileAllData = 0x9006
    SendProfileData = 0x9007
    DeleteProfile = 0x9008
    SetProfileData = 0x9009
    AdvancedTransfer = 0x9010
    GetFileInfoInBlock = 0x9011
    InitiateCaptureRecInSdram = 0x90C0  # 1 param (0xFFFFFFFF: no AF), no data
    AfDrive = 0x90C1
    ChangeCameraMode = 0x90C2
    DelImageSDRAM = 0x90C3
    GetLargeThumb = 0x90C4
    CurveDownload = 0x90C5
    CurveUpload = 0x90C6
    CheckEvent = 0x90C7                 # no params, data in: u16 n, n × (u16 code, u32 param)
    DeviceReady = 0x90C8                # no params, no data; DeviceBusy while busy
    SetPreWBData = 0x90C9
    GetVendorPropCodes = 0x90CA
    AfCaptureSDRAM = 0x90CB
    GetPreviewImg = 0x9200
    StartLiveView = 0x9201
    EndLiveView = 0x9202
    GetLiveViewImg = 0x9203
    MfDrive = 0x9204
    ChangeAfArea = 0x9205
    AfDriveCancel = 0x9206
    InitiateCaptureRecInMedia = 0x9207


class NikonProp(IntEnum):
    """Nikon device property codes (libgphoto2 PTP_DPC_NIKON_*)."""
    ExposureTime = 0xD100   # UINT32: numerator << 16 | denominator (seconds)
    ACPower = 0xD101
    WarningStatus = 0xD102
    MaximumShots = 0xD103


class PtpIpPacket(IntEnum):
    """PTP/IP packet types (ISO 15740:2013 Annex / CIPA DC-005)."""
    InitCommandRequest = 1
    InitCommandAck = 2
    InitEventRequest = 3
    InitEventAck = 4
    InitFail = 5
    OperationRequest = 6
    OperationResponse = 7
    Event = 8
    StartData = 9
    Data = 10
    Cancel = 11
    EndData = 12
    ProbeRequest = 13
    ProbeResponse = 14


class UsbClassRequest(IntEnum):
    """USB Still Image Capture Device class requests (USB SIC 1.0, 5.2)."""
    CancelRequest = 0x64
    GetExtendedEventData = 0x65
    DeviceReset = 0x66
    GetDeviceStatus = 0x67


#: the Still Image interface: class 6 (Image), subclass 1, protocol 1 (PIMA 15740)
USB_STILL_IMAGE_CLASS = (6, 1, 1)
#: PTP/IP's IANA-registered TCP port
PTPIP_PORT = 15740


def _name(tables: tuple[type[IntEnum], ...], code: int) -> str:
    for t in tables:
        try:
            return str(t(code).name)
        except ValueError:
            continue
    return f"0x{code:04X}(unnamed)"


def op_name(code: int) -> str:
    """Name of an operation code, vendor codes included (``0x9999(unnamed)`` otherwise)."""
    return _name((OperationCode, CanonOperation, NikonOperation), code)


def response_name(code: int) -> str:
    """Name of a response code (every standard code is named)."""
    return _name((ResponseCode,), code)


def format_name(code: int) -> str:
    return _name((ObjectFormat,), code)
